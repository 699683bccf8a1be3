"""Ground-truth simulator: synthetic mobile-mapping drives with exact truth.

``simulate_drive(SimConfig(...)) -> Drive`` (numpy arrays, no I/O) and
``write_drive(drive, out_dir)`` (``drive.mcap`` + ``metadata.yaml`` + ``truth/``).
Its own code paths: imports none of the algorithm modules it is used to check.
"""

from .config import Calibration, SimConfig
from .drive import Drive, Scan, simulate_drive
from .writer import write_drive

__all__ = ["Calibration", "Drive", "Scan", "SimConfig", "simulate_drive", "write_drive"]
