#!/usr/bin/env python3
"""Entry point: `python models/make_fixtures.py ARGS` runs vcot/fixtures.py (see models/README.md)."""
from vcot.fixtures import main

if __name__ == "__main__":
    main()
