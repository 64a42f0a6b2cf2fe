#!/usr/bin/env python3
"""Entry point: `python models/train_kind_check.py ARGS` runs vcot/kind_check.py (see models/README.md)."""
from vcot.kind_check import main

if __name__ == "__main__":
    main()
