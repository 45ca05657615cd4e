"""`python -m station` runs the station CLI."""

from station.app.cli import main

main()
