import os
import sys

# Let tests import their shared helpers (tests/lodcheck.py) as plain modules.
sys.path.insert(0, os.path.dirname(__file__))
