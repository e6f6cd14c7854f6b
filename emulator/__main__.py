"""``python -m brakebench.emulator``: the same as ``brakebench emulator``."""

from __future__ import annotations

import sys

from .cli import main

sys.exit(main())
