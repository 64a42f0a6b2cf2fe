#!/usr/bin/env python3
"""Entry point: `python models/int8_ceiling.py ARGS` runs vcot/int8_ceiling.py (see models/README.md)."""
from vcot.int8_ceiling import main

if __name__ == "__main__":
    main()
