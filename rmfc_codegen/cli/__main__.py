"""`python -m rmfc_codegen.cli` runs `rmfc`."""

import sys

from rmfc_codegen.cli import main

sys.exit(main())
