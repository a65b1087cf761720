"""The bottom layer: errors, atomic writes, the scan type, sensor profiles, projection, labels, ontology.

Everything else (calibration, sam_adapter, io, session, segmenter, workspace, app, commands)
imports from here; nothing here imports from them.
"""

from .errors import AnnotatorError as AnnotatorError
from .errors import file_error as file_error
from .scan import Scan as Scan
from .sensors import SensorProfile as SensorProfile
from .sensors import load_profile as load_profile
