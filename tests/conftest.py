import sys
from pathlib import Path

# the plain-loop reference protocol lives with the benchmarks (it is also their baseline)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
