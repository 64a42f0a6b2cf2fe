#!/usr/bin/env python3
"""Entry point: `python models/make_checkpoint.py ARGS` runs vcot/checkpoint.py (see models/README.md)."""
from vcot.checkpoint import main

if __name__ == "__main__":
    main()
