"""Creating a registered model, and setting an alias, are safe when another gate did it first: two queued
experiments on one MLflow store (``dvc queue start -j 2``) reach the create (or the alias) at the same
moment, and the later one used to fail its gate on the store's UNIQUE constraint. A real SQLite store,
no server."""

from __future__ import annotations

import mlflow
import pytest

from edgedrive.evaluate.registry import ALIAS_TRIES, ensure_registered_model, set_alias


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


class _RacedOnce:
    """A real client whose first alias write loses the race as MLflow's SQL store loses it: the parallel
    gate inserted the alias between this store call's look-up and its insert."""

    def __init__(self, client, other):
        self.client, self.other, self.calls = client, other, 0

    def set_registered_model_alias(self, name, alias, version):
        self.calls += 1
        if self.calls == 1:
            self.other.set_registered_model_alias(name, alias, "1")  # theirs, first
            raise mlflow.exceptions.MlflowException(
                "(sqlite3.IntegrityError) UNIQUE constraint failed: registered_model_aliases.workspace, "
                "registered_model_aliases.name, registered_model_aliases.alias")
        return self.client.set_registered_model_alias(name, alias, version)


def _two_versions(client):
    client.create_registered_model("edgedrive-int8")
    for _ in range(2):
        client.create_model_version("edgedrive-int8", "file:///tmp/none")


def test_an_alias_set_by_another_gate_in_between_is_set_again_to_ours(client, tmp_path):
    _two_versions(client)
    other = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    raced = _RacedOnce(client, other)
    set_alias(raced, "edgedrive-int8", "candidate", "2")
    assert raced.calls == 2  # retried once, and the alias now exists, so the retry updates it
    assert str(client.get_model_version_by_alias("edgedrive-int8", "candidate").version) == "2"  # the last writer's


class _Counted:
    """A real client whose alias writes are counted; ``always_raced``: every write loses the race."""

    def __init__(self, client, always_raced=False):
        self.client, self.always_raced, self.calls = client, always_raced, 0

    def set_registered_model_alias(self, name, alias, version):
        self.calls += 1
        if self.always_raced:
            raise mlflow.exceptions.MlflowException(
                "(sqlite3.IntegrityError) UNIQUE constraint failed: registered_model_aliases.workspace, "
                "registered_model_aliases.name, registered_model_aliases.alias")
        return self.client.set_registered_model_alias(name, alias, version)


def test_any_other_alias_error_is_raised(client):
    _two_versions(client)
    counted = _Counted(client)
    with pytest.raises(mlflow.exceptions.MlflowException) as raised:
        set_alias(counted, "edgedrive-int8", "candidate", "7")  # no such version
    assert "UNIQUE" not in str(raised.value)
    assert counted.calls == 1  # raised at once: only a lost race is tried again


def test_an_alias_that_loses_every_race_is_an_error_not_a_silent_return(client):
    _two_versions(client)
    counted = _Counted(client, always_raced=True)
    with pytest.raises(mlflow.exceptions.MlflowException, match="UNIQUE constraint failed: registered_model_aliases"):
        set_alias(counted, "edgedrive-int8", "candidate", "2")
    assert counted.calls == ALIAS_TRIES
    with pytest.raises(mlflow.exceptions.MlflowException):
        client.get_model_version_by_alias("edgedrive-int8", "candidate")  # it was never set
