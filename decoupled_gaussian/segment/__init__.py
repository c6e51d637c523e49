"""The segment stage (paper §4.1.2, §4.2 first paragraph): label maps → affinity features → click →
object O / scene S, and the support plane with gravity."""
from .config import SegmentConfig
from .features import AffinityModel, smooth_features, train_affinity
from .masks import ClickGrabCut, LabelSource, MaskDir, Sam2Video, SegmentInputs
from .select import Click, Selection, parse_click, select_object
from .support import SupportPlane, fit_support_plane, parse_up

__all__ = ["AffinityModel", "Click", "ClickGrabCut", "LabelSource", "MaskDir", "Sam2Video", "SegmentConfig",
           "SegmentInputs", "Selection", "SupportPlane", "fit_support_plane", "parse_click", "parse_up",
           "select_object", "smooth_features", "train_affinity"]
