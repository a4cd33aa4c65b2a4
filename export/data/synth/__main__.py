"""`python -m amr.export.data.synth --out DIR --split train --pairs N --seed S` (see cli.py)."""

import sys

from .cli import main

sys.exit(main())
