"""`python -m photoimpostor`: the same as the `photoimpostor` command."""
import sys

from .cli import main

sys.exit(main())
