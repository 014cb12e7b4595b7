"""Creating a registered model is safe when another gate made it first: two queued experiments on one
MLflow store (``dvc queue start -j 2``) reach the create at the same moment, and the later one used to
fail its gate on the store's UNIQUE constraint. A real SQLite store, no server."""

from __future__ import annotations

import mlflow
import pytest

from edgedrive.evaluate.registry import ensure_registered_model


@pytest.fixture
def client(tmp_path):
    return mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")


def test_the_first_call_creates_and_a_later_one_keeps_the_model(client):
    assert ensure_registered_model(client, "edgedrive-fp32", "first") is True
    assert ensure_registered_model(client, "edgedrive-fp32", "second") is False
    model = client.get_registered_model("edgedrive-fp32")
    assert model.description == "first"
    assert [m.name for m in client.search_registered_models()] == ["edgedrive-fp32"]


def test_a_model_made_by_another_client_in_between_is_not_an_error(client, tmp_path):
    # the parallel gate's own client, on the same store, wins the race
    mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").create_registered_model("edgedrive-int8", description="theirs")
    assert ensure_registered_model(client, "edgedrive-int8", "ours") is False
    assert client.get_registered_model("edgedrive-int8").description == "theirs"


def test_a_prompt_of_that_name_is_still_an_error(client):
    client.register_prompt("edgedrive-fp16", template="drive {{ track }}")
    with pytest.raises(mlflow.exceptions.MlflowException, match="prompt"):
        ensure_registered_model(client, "edgedrive-fp16", "a model")
