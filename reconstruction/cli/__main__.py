"""`python -m reconstruction.cli`: the library commands (no `serve`)."""
import sys

from . import main

sys.exit(main())
