"""serve-mesh build step: make open3d's plotly viewer import optional.

open3d-cpu is installed without its declared dependencies (dash, plotly, flask, nbformat, ipywidgets: about
150 MB that only its Jupyter and plotly viewers use), but ``open3d/visualization/__init__.py`` imports
``draw_plotly``, which imports plotly, on every ``import open3d``. This wraps those three imports in
``try/except ImportError``; it fails the build when the file no longer has them (a new open3d: revisit).
Usage: python patch_open3d.py SITE_PACKAGES
"""

import sys
from pathlib import Path

path = Path(sys.argv[1]) / "open3d" / "visualization" / "__init__.py"
src = path.read_text()
old = ("from .draw_plotly import get_plotly_fig\n"
       "from .draw_plotly import draw_plotly\n"
       "from .draw_plotly import draw_plotly_server\n")
if old not in src:
    sys.exit(f"{path}: the draw_plotly imports changed; revisit docker/patch_open3d.py")
new = ("try:  # the closet image has no plotly or dash: no plotly drawing\n"
       "    from .draw_plotly import get_plotly_fig, draw_plotly, draw_plotly_server\n"
       "except ImportError:\n"
       "    pass\n")
path.write_text(src.replace(old, new))
