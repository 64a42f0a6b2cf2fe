#!/usr/bin/env python3
"""Entry point: `python models/grounding_study.py ARGS` runs vcot/grounding.py (see models/README.md)."""
from vcot.grounding import main

if __name__ == "__main__":
    main()
