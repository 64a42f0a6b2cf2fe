#!/usr/bin/env python3
"""Entry point: `python models/make_scene.py ARGS` runs vcot/scene.py (see models/README.md)."""
from vcot.scene import main

if __name__ == "__main__":
    main()
