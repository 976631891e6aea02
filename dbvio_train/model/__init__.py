"""The DB-VIO network, built from the step modules that export turns into separate graphs.

``DBVIO.forward`` over a window is literally the loop of ``DBVIO.step``; every recurrent
module takes and returns its ``(h, c)`` explicitly.
"""

from .cmf import CrossModalFusion
from .config import ModelConfig
from .dbvio import DBVIO
from .decoder import Branch, LSTMStepCell
from .encoders import FlowNetEncoder, load_flownet_state_dict
from .inertial import InertialEncoder
from .visual_fusion import VisualFusion

__all__ = [
    "DBVIO",
    "Branch",
    "CrossModalFusion",
    "FlowNetEncoder",
    "InertialEncoder",
    "LSTMStepCell",
    "ModelConfig",
    "VisualFusion",
    "load_flownet_state_dict",
]
