"""Compatibility module: the C export now lives in :mod:`ccm_casadi.codegen`.

``python -m ccm_casadi.export_c SCENARIO --out DIR`` still works (it runs
:func:`ccm_casadi.codegen.main`), and the public names are re-exported here.
"""

import sys

from .codegen import (
    OUTSIDE_BOX_FLAG,
    RETURN_CODES,
    CClosedLoopController,
    CClosedLoopResult,
    CController,
    CControlResult,
    ExportedController,
    ExportSettings,
    build_shared_library,
    export_controller,
    generate_sources,
    load_metric,
    main,
)

__all__ = ["ExportSettings", "ExportedController", "CControlResult", "CController",
           "CClosedLoopResult", "CClosedLoopController", "RETURN_CODES", "OUTSIDE_BOX_FLAG",
           "generate_sources", "export_controller", "build_shared_library", "load_metric",
           "main"]

if __name__ == "__main__":
    sys.exit(main())
