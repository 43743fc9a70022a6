import pathlib
import sys

# Tests import helpers (ros_helpers) and the in-tree packages without installing them.
HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))
