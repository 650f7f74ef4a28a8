"""Client SDK: `Localizer` runs a scene's APR model locally, keeps it updated and uploads images.

Imports only `shared` (plus numpy, cv2, httpx, torch, onnxruntime), never `server`.
"""

from client.localizer import Localizer, LocalizeResult, ModelUnavailable

__all__ = ["Localizer", "LocalizeResult", "ModelUnavailable"]
