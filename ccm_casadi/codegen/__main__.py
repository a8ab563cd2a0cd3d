"""``python -m ccm_casadi.codegen SCENARIO --out DIR``: see :func:`ccm_casadi.codegen.main`."""

import sys

from .cli import main

sys.exit(main())
