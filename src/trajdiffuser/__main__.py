"""`python -m trajdiffuser ...` is the `trajdiffuser` command."""

import sys

from .cli import main

sys.exit(main())
