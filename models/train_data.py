#!/usr/bin/env python3
"""Entry point: `python models/train_data.py ARGS` runs vcot/train_data.py (see models/README.md)."""
from vcot.train_data import main

if __name__ == "__main__":
    main()
