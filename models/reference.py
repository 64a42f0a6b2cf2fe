#!/usr/bin/env python3
"""Entry point: `python models/reference.py ARGS` runs vcot/reference.py (see models/README.md)."""
from vcot.reference import main

if __name__ == "__main__":
    main()
