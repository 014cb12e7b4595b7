"""The registered model's code (MLflow "models from code"): a precision's encoder + actor bundle as an
MLflow pyfunc, so ``mlflow.pyfunc.load_model("models:/edgedrive-int8@champion")`` acts on a frame.

MLflow stores this file beside the ONNX files and runs it when the model is loaded; it imports only
``edgedrive.edge.models`` (numpy and onnxruntime), which the registered model carries as its code.
Loading checks each file's sha256 against the bundle's manifest, as the edge node does.

Input: ``{"pixels": uint8 [N, 80, 160, 3], "nav": float32 [N, 5]}``; output: the action mean float32
[N, 2] (steer, throttle), what the edge node returns before exploration noise.
"""

from __future__ import annotations

import json

import mlflow
import numpy as np

from edgedrive.edge.models import load_policy_pair


class BundlePolicy(mlflow.pyfunc.PythonModel):
    def load_context(self, context) -> None:
        manifest = json.loads(open(context.artifacts["manifest"], "rb").read())
        files = manifest["files"]
        self.policy = load_policy_pair(context.artifacts["encoder"], files["encoder.onnx"]["sha256"],
                                       context.artifacts["actor"], files["actor.onnx"]["sha256"])

    def predict(self, context, model_input, params=None) -> np.ndarray:
        return self.policy.means(np.asarray(model_input["pixels"]), np.asarray(model_input["nav"], dtype=np.float32))


mlflow.models.set_model(BundlePolicy())
