"""Every format HandStudio has, in the one table (engine.formats.table.TABLE).

Importing this module registers them all: the data-level formats (engine.formats: point
clouds, depth images, recordings, RealSense files, the public datasets, model files) and
those registered by the modules that read and write them, imported here: pose files
(engine.formats.pose_file), fit results (engine.fit.result), pose sequences
and their animated and CSV exports (engine.files.animation), projects
(engine.files.project) and what `handstudio export` writes from a fit (engine.files.export).
The command line and the window import it before they dispatch on the whole table: a file
to open (app.session.read_file), the open and export dialogs' filters
(app.controllers.files), an export's format (app.commands.export).

    from handstudio.engine.files.catalog import TABLE
    TABLE.find("scan.ply", "cloud").read("scan.ply")         # a Frame
    TABLE.named("glb", "export").write(out, source)          # the rigged hand
"""
from __future__ import annotations

import handstudio.engine.files.animation  # noqa: F401  (pose sequences, their exports)
import handstudio.engine.files.export  # noqa: F401  (what handstudio export writes)
import handstudio.engine.files.project  # noqa: F401  (projects)
import handstudio.engine.formats.pose_file  # noqa: F401  (pose files)
import handstudio.engine.fit.result  # noqa: F401  (fit results)
import handstudio.engine.formats  # noqa: F401  (the data-level formats)
from handstudio.engine.formats.table import TABLE, Format

__all__ = ["TABLE", "Format"]
