"""Files: one module per format, one table, one frame-source protocol.

The home of the files HandStudio reads and writes (docs/file-formats.md,
docs/data-layout.md):

    table.py          the format table: one row (Format) per format: its kind, suffixes,
                      detect, reader and writer; TABLE.find(path, kinds) dispatches
    sequence.py       FrameSequence, the protocol of recorded frames (len, frame(i,
                      options), iteration, timestamps, camera, name, subset, frame_ref),
                      and the frame selections of --frames
    clouds.py         load_points / save_points and the checks every cloud reader shares
    ply.py            PLY clouds and meshes (the one PLY reader and writer)
    text.py           XYZ / TXT / CSV / PTS clouds
    numpy_cloud.py    NPY / NPZ clouds
    obj.py            OBJ clouds (vertices) and meshes
    pcd.py            PCD clouds (LZF: cloud_kernels.py, compiled)
    depth_image.py    depth images: 16-bit PNG, 2-D NPY
    recording.py      recording folders (camera.json), subject and dataset folders, the
                      recording writer
    realsense_file.py RealSense recordings (.bag ROS1, .db3 ROS2), read without
                      the SDK
    datasets/         the public datasets as they ship: NYU, ICVL, MSRA15, BigHand
    model_file.py     the model file's row (its reader and writer are
                      engine.model.hand_model's: the model layer reads its own files)

Where it sits. These formats need the data's basic types (engine.data.camera.Camera,
engine.data.frame.Frame, the depth pipeline engine.data.depth) and are needed by the
data's live sources (engine.data.sources replays and records recordings), its synthetic
datasets (engine.data.synth writes recordings) and the command line's inputs
(engine.data.inputs). So in the engine's layers formats is a sibling of data ("data :
formats" in pyproject.toml), and a second contract orders the two: the sources, synth,
realsense and inputs above formats, the depth pipeline, frame and camera below it. The
part imports nothing above data: not solve, fit, learn, evaluate or files.

Where the table lives, and why there. The table (engine.formats.table.TABLE) is here, low,
so that every format can register its row without an upward import: a data-level format
here, and a format of an object made higher up from the module that makes it, when that
module is imported: fit results (engine.fit.result), pose sequences and the animated
export (engine.files.animation), projects (engine.files.project) and the exports
(engine.files.export). Importing this package registers every data-level format but the
pose files (engine.formats.pose_file, registered after them, where engine.files.catalog
imports it); importing engine.files.catalog registers every format there is, which is what the command line and the window do before they dispatch on the
whole table (a file to open, an export to write). A table in a part above all readers
would have left the data's own consumers (recordings in the sources, datasets in the
fit) without it.
"""
from __future__ import annotations

# registered in this order (the order lookups try rows with a detect, and that of the
# suffixes in messages and dialogs)
from handstudio.engine.formats import table, sequence  # noqa: F401,I001
from handstudio.engine.formats import ply, text, numpy_cloud, obj, pcd  # noqa: F401,I001
from handstudio.engine.formats import clouds, depth_image  # noqa: F401,I001
from handstudio.engine.formats import recording, realsense_file, datasets, model_file  # noqa: F401,I001
