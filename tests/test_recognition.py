"""The ST-GCN recogniser: it learns the sample's actions, its file round-trips, bad files are refused."""

import json

import pytest
import torch

from prepare.core.errors import PrepareError
from prepare.rtvae import recognition as rec
from prepare.rtvae.data import MotionDataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    out = tmp_path_factory.mktemp("recognizer")
    summary = rec.train_recognizer(shards, out, rec.Schedule(steps=200, seed=0), say=lambda _: None)
    return out, summary


def test_the_recogniser_learns_the_sample(trained):
    out, summary = trained
    print(f"recogniser accuracy: train {summary['accuracy_train']:.3f} ({summary['windows_train']} windows), "
          f"test {summary['accuracy_test']} ({summary['windows_test']} windows), {summary['seconds']} s")
    assert summary["accuracy_train"] >= 0.9
    assert summary["windows_train"] > 10 and summary["windows_test"] >= 1
    assert json.loads((out / "recognizer.json").read_text())["accuracy_train"] == summary["accuracy_train"]


def test_a_saved_recogniser_round_trips(trained, shards):
    out, summary = trained
    model, meta = rec.load_recognizer(out / rec.RECOGNIZER)
    assert not model.training and meta["summary"] == summary and len(meta["classes"]) == 157
    state = torch.load(out / rec.RECOGNIZER, weights_only=True)  # only tensors and plain containers
    assert set(state["config"]) >= {"pose_dim", "num_classes", "channels"}
    windows = rec.action_windows(MotionDataset(shards, "train", 60, "single"), 60, 15)
    _, predicted = rec.features_and_predictions(model, [x for x, _ in windows])
    labels = torch.tensor([label for _, label in windows])
    assert (torch.as_tensor(predicted) == labels).double().mean().item() == pytest.approx(summary["accuracy_train"])


def test_training_is_deterministic(shards, tmp_path):
    for run in ("a", "b"):
        rec.train_recognizer(shards, tmp_path / run, rec.Schedule(steps=3, seed=5), say=lambda _: None)
    a = torch.load(tmp_path / "a" / rec.RECOGNIZER, weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b" / rec.RECOGNIZER, weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    rec.train_recognizer(shards, tmp_path / "c", rec.Schedule(steps=3, seed=6), say=lambda _: None)
    c = torch.load(tmp_path / "c" / rec.RECOGNIZER, weights_only=True)["state_dict"]
    assert not all(torch.equal(a[k], c[k]) for k in a)


class Payload:  # any object a pickle could carry
    pass


def test_a_file_with_a_pickled_object_is_refused(trained, tmp_path):
    out, _ = trained
    state = torch.load(out / rec.RECOGNIZER, weights_only=True)
    state["extra"] = Payload()
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    with pytest.raises(PrepareError, match="not a recogniser file") as info:
        rec.load_recognizer(bad)
    assert "\n" not in str(info.value)
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(PrepareError):
        rec.load_recognizer(tmp_path / "text.pt")
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(PrepareError, match="format marker"):
        rec.load_recognizer(tmp_path / "other.pt")
    with pytest.raises(PrepareError, match="not found"):
        rec.load_recognizer(tmp_path / "missing.pt")


def test_outputs_do_not_depend_on_padding():
    torch.manual_seed(0)
    model = rec.Recognizer(rec.RecognizerConfig(pose_dim=66, num_classes=5)).eval()  # SMPL-X: 22 joints
    short, long = torch.randn(17, 22 * 6 + 3), torch.randn(50, 22 * 6 + 3)
    alone = rec.features_and_predictions(model, [short])[0]
    padded = rec.features_and_predictions(model, [short, long])[0]
    assert alone.shape == (1, 32) and torch.allclose(torch.as_tensor(alone[0]), torch.as_tensor(padded[0]), atol=1e-5)
    logits, feats = model(torch.randn(2, 30, 135), torch.ones(2, 30, dtype=torch.bool))
    assert logits.shape == (2, 5) and feats.shape == (2, 32)


def test_the_adjacency_follows_the_smpl_tree():
    a = rec.adjacency(24)
    assert a.shape == (3, 24, 24)
    full = a.sum(0)
    assert torch.allclose(full, full.T)
    assert full[0, 3] > 0 and full[0, 4] == 0  # pelvis - spine1 are linked; pelvis - left knee are not
    assert rec.adjacency(22, partitioned=False).shape == (1, 22, 22)


def test_the_recogniser_learns_the_evaluation_sample(eval_shards, tmp_path):
    summary = rec.train_recognizer(eval_shards, tmp_path / "rec", rec.Schedule(steps=1000), say=lambda m: None)
    assert summary["windows_test"] >= 80 and summary["accuracy_test"] >= 0.9, summary
