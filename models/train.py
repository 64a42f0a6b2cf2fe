#!/usr/bin/env python3
"""Entry point: `python models/train.py ARGS` runs vcot/train.py (see models/README.md)."""
from vcot.train import main

if __name__ == "__main__":
    main()
