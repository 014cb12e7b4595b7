"""The MLflow UI links ``scripts/dev ui`` prints: the pipeline's runs in model-training mode (MLflow 3
otherwise opens an experiment on its GenAI traces page) and each registered model's versions."""

from __future__ import annotations

EXPERIMENT = "edgedrive"


def links(store: str, port: int, experiment: str = EXPERIMENT) -> list[str]:
    """Readable lines with the links; the experiment and models that exist in ``store``."""
    import mlflow

    from edgedrive.evaluate.registry import PRECISIONS, model_name

    base = f"http://127.0.0.1:{port}"
    client = mlflow.MlflowClient(tracking_uri=store)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return [f"[dev] MLflow UI on {base} (no {experiment!r} runs yet: run scripts/dev repro)"]
    lines = [f"[dev] the pipeline's runs (one parent run per dvc repro): {base}/#/experiments/{found.experiment_id}"
             "?workflowType=machine_learning"]
    for precision in PRECISIONS:
        try:
            client.get_registered_model(model_name(precision))
        except mlflow.exceptions.MlflowException:
            continue
        lines.append(f"[dev] {model_name(precision)}: {base}/#/models/{model_name(precision)}")
    lines.append("[dev] compare versions: python -m edgedrive versions")
    return lines
