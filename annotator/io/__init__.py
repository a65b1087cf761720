"""Reading scans, labels and datasets (loaders return ``annotator.core.Scan``).

``load_scan`` reads one file of any supported format; ``open_dataset`` lists the frames of a
SemanticKITTI / RELLIS-3D layout or a flat folder without loading them.
"""

from ._dataset import Dataset, Frame, format_poses, labels_ontology, open_dataset, read_poses
from ._formats import FORMATS, SCAN_SUFFIXES, default_label_path, detect_format, find_label_file, load_scan

__all__ = [
    "Dataset", "Frame", "FORMATS", "SCAN_SUFFIXES",
    "default_label_path", "detect_format", "find_label_file", "format_poses", "labels_ontology", "load_scan",
    "open_dataset",
    "read_poses",
]
