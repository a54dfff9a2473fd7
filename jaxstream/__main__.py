"""`python -m jaxstream`: the same command line as `jaxstream`."""

import sys

from .cli import main

sys.exit(main())
