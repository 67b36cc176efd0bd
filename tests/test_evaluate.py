"""The evaluation protocol on stub generators (the real models are tested in test_rtvae.py)."""

import numpy as np
import pytest
import torch

from prepare.rtvae import evaluate as ev
from prepare.rtvae.data import MotionDataset
from prepare.rtvae.recognition import Recognizer, RecognizerConfig

torch.set_num_threads(1)
FRAMES = 60


@pytest.fixture(scope="module")
def recognizer(shards):
    torch.manual_seed(0)  # untrained: the protocol, not the recogniser, is under test here
    model = Recognizer(RecognizerConfig(pose_dim=72, num_classes=157))
    model.scale.fit(*MotionDataset(shards, "train", FRAMES, "single").feature_stats())
    return model.eval()


class Stub:
    """net.generate(labels, frames, chunk, generator, ends) in blocks of ``chunk`` frames."""

    def __init__(self, make):
        self.make, self.calls = make, []

    def generate(self, labels, frames, chunk=64, generator=None, ends=None):
        assert len(ends) == len(labels) and ends[-1] == frames and all(b > a for a, b in zip([0] + ends, ends))
        self.calls.append((labels.tolist(), list(ends)))
        x = self.make(labels.tolist(), frames, list(ends), generator)
        for start in range(0, frames, chunk):
            yield x[start:start + chunk]


def real_data_stub(shards):
    known = {}
    for split in ("train", "test"):
        for w in ev.conditioning_windows(shards, split, FRAMES)[0]:
            known[(tuple(w["labels"]), tuple(w["ends"]))] = w["x"]
    return Stub(lambda labels, frames, ends, generator: known[(tuple(labels), tuple(ends))])


def test_partition_and_cut():
    assert ev.partition([(20, 95), (95, 167), (166, 242)], 300) == [95, 166, 300]
    assert ev.partition([(0, 35), (0, 6)], 35) == [17, 35]  # nested actions: the midpoint
    assert ev.partition([(0, 5), (0, 5), (0, 5)], 3) == [1, 2, 3]  # every action keeps a frame
    with pytest.raises(ValueError):
        ev.partition([(0, 1)] * 4, 3)
    x = torch.arange(10.0)[:, None].repeat(1, 9)  # one joint: 6 rotation values, 3 translation
    segments = ev.cut(x, [4, 10], joints=1, max_frames=4)
    assert [k for k, _ in segments] == [0, 1]
    assert segments[1][1][:, 0].tolist() == [5, 6, 7, 8]  # centre-cropped
    assert segments[1][1][:, 6].tolist() == [0, 1, 2, 3]  # translation from the segment's first frame
    assert [k for k, _ in ev.cut(x, [1, 10], joints=1, min_frames=2)] == [1]


def test_a_stub_emitting_real_data_scores_perfectly(shards, recognizer):
    stub = real_data_stub(shards)
    result = ev.evaluate_model(stub, recognizer, shards, FRAMES, repetitions=2, say=lambda _: None)
    m = result["metrics"]
    assert result["sequences"] == {"train": 10, "test": 1} and result["segments"]["train"] >= 10
    assert len(stub.calls) == 2 * 11
    assert set(m) == {"accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
                      "diversity_tr_gt", "diversity_tr_gen", "multimodality_tr_gt", "multimodality_tr_gen",
                      "semantic_tr_gen", "semantic_test_gen"}
    assert all(set(v) == {"mean", "interval"} for v in m.values())
    assert m["accuracy_tr_gen"] == m["accuracy_tr_gt"] and m["accuracy_test_gen"] == m["accuracy_test_gt"]
    assert abs(m["fid_tr_gen"]["mean"]) < 1e-3
    assert m["diversity_tr_gen"] == pytest.approx(m["diversity_tr_gt"])
    assert m["multimodality_tr_gen"] == pytest.approx(m["multimodality_tr_gt"])
    assert m["semantic_tr_gen"] == {"mean": 1.0, "interval": 0.0}
    assert "repetitions" in ev.format_results(result)


def test_a_stub_with_class_constant_features(shards, recognizer):
    def constant(labels, frames, ends, generator):
        x = torch.zeros(frames, 24 * 6 + 3)
        for k, (a, b) in enumerate(zip([0] + ends, ends)):
            x[a:b, :144] = labels[k] / 157 + torch.randn(1, generator=generator)
        return x

    result = ev.evaluate_model(Stub(constant), recognizer, shards, FRAMES, repetitions=3, labels_from=("train",),
                               match="set", say=lambda _: None)
    m = result["metrics"]
    assert result["labels_from"] == ["train"] and "accuracy_test_gen" not in m
    assert m["fid_tr_gen"]["mean"] > 1e-2 and m["fid_tr_gen"]["interval"] > 0
    assert m["semantic_tr_gen"]["mean"] < 1.0
    again = ev.evaluate_model(Stub(constant), recognizer, shards, FRAMES, repetitions=3, labels_from=("train",),
                              match="set", say=lambda _: None)
    assert again["metrics"] == m  # repeatable


def test_conditioning_follows_the_windows(shards):
    windows, dataset = ev.conditioning_windows(shards, "train", FRAMES)
    for i, w in enumerate(windows):
        item = dataset[i]
        assert w["labels"] == item["labels"].tolist() and w["ends"][-1] == len(item["x"]) <= FRAMES
        assert np.all(np.diff([0] + w["ends"]) > 0)
    single, _ = ev.conditioning_windows(shards, "train", FRAMES, mode="single")
    assert all(len(w["labels"]) == 1 for w in single)
