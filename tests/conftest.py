import os
import sys

# Tests import their helpers (e.g. minigrid_mirror) as top-level modules.
sys.path.insert(0, os.path.dirname(__file__))
