"""Offline replay of recorded runs through the same Estimator/Verifier handlers as the live
services (`selfcal_core.calibrate`), and republishing a recording onto Zenoh."""

from .replay import SELECTION_SECTIONS, Recording, Replayed, read_recording, replay, result_json, write_mcap
from .report import write_report
from .republish import republish

__all__ = ["SELECTION_SECTIONS", "Recording", "Replayed", "read_recording", "replay", "republish", "result_json",
           "write_mcap", "write_report"]
