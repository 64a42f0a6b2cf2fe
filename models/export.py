#!/usr/bin/env python3
"""Entry point: `python models/export.py ARGS` runs vcot/export.py (see models/README.md)."""
from vcot.export import main

if __name__ == "__main__":
    main()
