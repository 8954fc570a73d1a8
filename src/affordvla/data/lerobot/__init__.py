"""LeRobot dataset format (codebase v3.0 read/write, v2.1 read), interoperable with LeRobot 0.4.x.

- ``LeRobotReader(root)``: metadata, the frame table as numpy, camera frames decoded on demand.
- ``LeRobotWriter(root, fps=..., features=...)``: writes v3.0 that ``lerobot.LeRobotDataset`` loads.
- ``add_string_columns(root, {name: values})``: per-frame string columns, declared in info.json.
- ``encode_video`` / ``VideoDecoder``: the PyAV video helpers both use.
- :mod:`.samples` (not imported here: it needs torch and the config schema): a dataset as model
  samples (``LeRobotChunkDataset``) and its start-up check against a config (``check_source``).

The ``lerobot`` package itself is not a dependency (it pins an older torch); tools/lerobot_interop.py
checks interoperability from a side venv (tools/setup_lerobot_venv.sh).
"""

from .errors import DatasetFormatError, DatasetFrameError
from .reader import Episode, LeRobotReader
from .strings import add_string_columns
from .video import VideoDecoder, encode_video
from .writer import LeRobotWriter

__all__ = [
    "LeRobotReader",
    "LeRobotWriter",
    "Episode",
    "DatasetFormatError",
    "DatasetFrameError",
    "add_string_columns",
    "encode_video",
    "VideoDecoder",
]
