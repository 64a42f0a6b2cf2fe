#!/usr/bin/env python3
"""Entry point: `python models/make_jpeg_cases.py ARGS` runs vcot/jpeg_cases.py (see models/README.md)."""
from vcot.jpeg_cases import main

if __name__ == "__main__":
    main()
