import sys
from pathlib import Path

# Test tooling (the fault relay) lives beside the tests.
sys.path.insert(0, str(Path(__file__).resolve().parent))
