#!/usr/bin/env python3
"""Entry point: `python models/convert_dataset.py ARGS` runs vcot/convert_dataset.py (see models/README.md)."""
from vcot.convert_dataset import main

if __name__ == "__main__":
    main()
