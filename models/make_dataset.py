#!/usr/bin/env python3
"""Entry point: `python models/make_dataset.py ARGS` runs vcot/dataset.py (see models/README.md)."""
from vcot.dataset import main

if __name__ == "__main__":
    main()
