"""`python -m station` runs the station CLI."""

from station.cli import main

main()
