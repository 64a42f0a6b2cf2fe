#!/usr/bin/env python3
"""Entry point: `python models/commission.py ARGS` runs vcot/commission.py (see models/README.md)."""
from vcot.commission import main

if __name__ == "__main__":
    main()
