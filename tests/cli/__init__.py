"""Tests of the `station` command line as an operator uses it."""
