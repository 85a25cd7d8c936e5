"""`python -m jflex ...`: the `jflex` command."""

import sys

from .report import main

sys.exit(main())
