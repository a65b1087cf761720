"""SAM behind ONNX Runtime: model files, sessions, a prompt predictor, an embedding cache and
pseudo-RGB images. UI-free and without LiDAR knowledge; the annotator builds on it.

Layers, as in segment-anything: :class:`SamOnnxBackend` (the model), :class:`SamPredictor`
(``set_image`` once, ``predict`` per prompt), :class:`EmbeddingCache` (kept apart), plus
:func:`build_pseudo_rgb` and :class:`SamView` for turning range images into SAM inputs.
"""

from ._backend import Decoded as Decoded
from ._backend import Embedding as Embedding
from ._backend import EncodeCancel as EncodeCancel
from ._backend import EncodeCancelled as EncodeCancelled
from ._backend import SamOnnxBackend as SamOnnxBackend
from ._backend import default_providers as default_providers
from ._backend import sam_pick as sam_pick
from ._cache import EmbeddingCache as EmbeddingCache
from ._cache import make_key as make_key
from ._models import DEFAULT_MODEL as DEFAULT_MODEL
from ._models import KNOWN_MODELS as KNOWN_MODELS
from ._models import ModelFiles as ModelFiles
from ._models import ModelReport as ModelReport
from ._models import check_model as check_model
from ._models import default_models_dir as default_models_dir
from ._models import derive_multimask_decoder as derive_multimask_decoder
from ._models import ensure_multimask_decoder as ensure_multimask_decoder
from ._models import fetch_default_model as fetch_default_model
from ._models import find_models as find_models
from ._models import locate_model as locate_model
from ._models import onnx_structure_problem as onnx_structure_problem
from ._predictor import Prediction as Prediction
from ._predictor import SamPredictor as SamPredictor
from ._pseudo_rgb import CHANNEL_FOR_LETTER as CHANNEL_FOR_LETTER
from ._pseudo_rgb import PRESETS as PRESETS
from ._pseudo_rgb import SamView as SamView
from ._pseudo_rgb import build_pseudo_rgb as build_pseudo_rgb
from ._pseudo_rgb import hole_fill_index as hole_fill_index
from ._pseudo_rgb import pick_view as pick_view
from ._pseudo_rgb import plan_views as plan_views
from ._pseudo_rgb import scale_channel as scale_channel
from ._pseudo_rgb import stretch_rows as stretch_rows
from ._pseudo_rgb import unstretch_rows as unstretch_rows
from ._transform import ResizeLongestSide as ResizeLongestSide

__all__ = [
    "CHANNEL_FOR_LETTER",
    "DEFAULT_MODEL",
    "KNOWN_MODELS",
    "PRESETS",
    "Decoded",
    "Embedding",
    "EmbeddingCache",
    "EncodeCancel",
    "EncodeCancelled",
    "ModelFiles",
    "ModelReport",
    "Prediction",
    "ResizeLongestSide",
    "SamOnnxBackend",
    "SamPredictor",
    "SamView",
    "build_pseudo_rgb",
    "check_model",
    "default_models_dir",
    "default_providers",
    "derive_multimask_decoder",
    "ensure_multimask_decoder",
    "fetch_default_model",
    "find_models",
    "hole_fill_index",
    "locate_model",
    "make_key",
    "onnx_structure_problem",
    "pick_view",
    "plan_views",
    "sam_pick",
    "scale_channel",
    "stretch_rows",
    "unstretch_rows",
]
