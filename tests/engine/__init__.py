"""Tests of the procedure engine, run files, progress and the procedure loader."""
