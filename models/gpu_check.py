#!/usr/bin/env python3
"""Entry point: `python models/gpu_check.py ARGS` runs vcot/gpu_check.py (see models/README.md)."""
import sys

from vcot.gpu_check import main

if __name__ == "__main__":
    sys.exit(main())
