"""tests/reliability: the fault proxy and run helpers live in faultproxy.py beside this file."""

import sys
from pathlib import Path

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)
