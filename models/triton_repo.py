#!/usr/bin/env python3
"""Entry point: `python models/triton_repo.py ARGS` runs vcot/triton_repo.py (see models/README.md)."""
from vcot.triton_repo import main

if __name__ == "__main__":
    main()
