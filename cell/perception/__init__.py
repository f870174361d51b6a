"""Perception: camera frames -> a Scene (cliffs, block poses and lengths) with a confidence
per block.

    scene = scan([(source, T_table_cam), ...], config)     # real camera or recorded views
    scene, report = scan_twin(world, seed, noise)          # the twin's camera, vs the truth
    check_confidence(scene, threshold)                     # the design stage's gate

Modules: camera (FrameSource over RealSense / bag / software device), markers (ArUco
poses refined with depth), blocks (height map, lengths, fusion, confidence), calibration
(eye-in-hand), twin (scan the twin and compare with its truth).
"""
from .blocks import DEFAULT_THRESHOLD, check_confidence, scan, scan_detailed
from .config import PerceptionConfig, PerceptionError
from .twin import compare, scan_twin

__all__ = ["scan", "scan_detailed", "scan_twin", "compare", "check_confidence", "PerceptionConfig",
           "PerceptionError", "DEFAULT_THRESHOLD"]
