"""The trainer's run folder: checkpoints at the end and on Ctrl-C, resuming with the run's own settings,
the CSV log with its validation column, the loss plot, TensorBoard events, the device choice."""

import csv
import io
import json
import os
import pickle
import shutil
import signal
import sys
import types

import pytest
import torch
from click.testing import CliRunner

from prepare import cli
from prepare.core.errors import PrepareError
from prepare.rtvae import train as trainer
from prepare.rtvae.train import train

TINY = ["model.d_model=32", "model.heads=2", "model.ff=64", "model.layers=1", "model.min_frames=20",
        "model.num_frames=40", "train.batch_size=8", "train.lr=3e-3", "train.log_every=1",
        "train.checkpoint_every=1000", "train.schedule=constant", "train.warmup=0"]


def quiet(_):
    pass


def rows(run):
    with open(run / "log.csv", newline="") as file:
        return list(csv.DictReader(file))


def invoke(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args], catch_exceptions=False)


def sets(settings):
    return [part for setting in settings for part in ("--set", setting)]


def test_the_learning_rate_warms_up_then_decays_and_the_kl_weight_rises():
    cfg = trainer.TrainConfig(steps=1000, lr=1e-3, warmup=100, schedule="cosine", min_lr=0.1, kl_warmup=200)
    rates = [trainer.learning_rate(cfg, step) for step in range(1000)]
    assert rates[0] == pytest.approx(1e-5) and rates[99] == pytest.approx(1e-3)  # linear warmup to lr
    assert rates[549] == pytest.approx(0.55e-3, rel=1e-2)  # halfway down the cosine: (1 + 0.1) / 2
    assert rates[-1] == pytest.approx(1e-4) and all(a >= b for a, b in zip(rates[99:], rates[100:]))
    flat = trainer.TrainConfig(steps=1000, lr=1e-3, warmup=0, schedule="constant")
    assert {trainer.learning_rate(flat, step) for step in (0, 500, 999)} == {1e-3}
    model = trainer.ModelConfig(kl_weight=1e-2)
    assert [trainer.kl_weight(model, cfg, s) for s in (0, 99, 199, 900)] == pytest.approx([5e-5, 5e-3, 1e-2, 1e-2])


def test_a_short_run_keeps_a_checkpoint_a_log_with_validation_and_a_plot(shards, tmp_path):
    run = tmp_path / "run"
    result = invoke("train", "--shards", shards, "--out", run, "--steps", 5, *sets(TINY),
                    "--set", "train.log_every=2", "--set", "train.validate_every=2", "--set", "model.d_model=48")
    assert result.exit_code == 0, result.output
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 5 and state["model_config"]["d_model"] == 48  # at the end, though checkpoint_every=1000
    log = rows(run)
    assert list(log[0]) == trainer.COLUMNS and [int(r["step"]) for r in log] == [2, 4, 5]
    assert all(r["val_rc"] and r["val_kl"] and r["active"] for r in log) and all(float(r["lr"]) == 3e-3 for r in log)
    assert all(0 <= float(r["active"]) <= 1 and float(r["val_kl"]) >= 0 for r in log)
    scored = trainer.evaluate_checkpoint(run / "checkpoint.pt", shards, "test")
    assert float(log[-1]["val_rc"]) == pytest.approx(scored["rc"], rel=1e-5)  # the test split, at the last step
    assert (run / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = result.output.splitlines()  # not a terminal: no bar, but a line at every log step
    assert [line.split()[1] for line in lines if line.startswith("step")] == ["2/5", "4/5", "5/5"]
    assert "val_rc" in lines[-3] and "steps/s" in lines[-3] and "step/s" not in result.output.replace("steps/s", "")


def test_validation_only_where_asked_and_the_plot_at_intervals(shards, tmp_path, monkeypatch):
    plotted = []
    monkeypatch.setattr(trainer, "plot_log", lambda log, png: plotted.append(len(rows(log.parent))))
    said = []
    train(shards, tmp_path, "rtvae", TINY + ["train.validate_every=3", "train.steps=7"], say=said.append)
    log = rows(tmp_path)
    assert [r["step"] for r in log if r["val_rc"]] == ["3", "6", "7"]  # every 3 steps and at the end
    assert plotted == [3, 6, 7]  # redrawn at each validation, and at the end with every row
    assert any(line.endswith("test sequences every 3 steps and at the end") for line in said), said
    said.clear()
    train(shards, tmp_path / "short", "rtvae", TINY + ["train.validate_every=250", "train.steps=2"], say=said.append)
    assert any(line.endswith("test sequences at the end") for line in said), said  # not "every 250 steps"


def test_shards_without_a_test_split_train_without_validation(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    index = json.loads((copy / "manifest.json").read_text())
    index["shards"] = [s for s in index["shards"] if s["split"] != "test"]
    (copy / "manifest.json").write_text(json.dumps(index))
    said = []
    train(copy, tmp_path / "run", "rtvae", TINY + ["train.steps=2"], say=said.append)
    assert "no validation: these shards have no test split" in said
    assert [r["val_rc"] for r in rows(tmp_path / "run")] == ["", ""]


def _interrupt_at(monkeypatch, at, how):
    real = trainer._gradients

    def step(net, optimizer, batch, cfg, n, run):
        if n == at:
            how()
        return real(net, optimizer, batch, cfg, n, run)

    monkeypatch.setattr(trainer, "_gradients", step)


def _raise():
    raise KeyboardInterrupt


def test_ctrl_c_saves_a_checkpoint_and_the_resumed_run_matches_an_uninterrupted_one(shards, tmp_path, monkeypatch):
    straight = train(shards, tmp_path / "a", "rtvae", TINY + ["train.steps=10"], say=quiet)
    _interrupt_at(monkeypatch, 6, _raise)  # in step 7, before it changes anything
    with pytest.raises(trainer.Interrupted, match=r"interrupted at step 6 of 10; continue with --resume") as stopped:
        train(shards, tmp_path / "b", "rtvae", TINY + ["train.steps=10"], say=quiet)
    assert stopped.value.step == 6 and torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 6
    assert str(pickle.loads(pickle.dumps(stopped.value))) == str(stopped.value)  # as from a worker process
    monkeypatch.undo()
    resumed = train(shards, tmp_path / "b", start="resume", say=quiet)  # the run's own model, steps and settings
    assert [h["step"] for h in resumed] == list(range(7, 11))
    assert [h["loss"] for h in resumed] == [h["loss"] for h in straight[6:]]
    assert [r["step"] for r in rows(tmp_path / "b")] == [str(n) for n in range(1, 11)]
    a, b = (torch.load(tmp_path / p / "checkpoint.pt", weights_only=True) for p in "ab")
    assert a["step"] == b["step"] == 10 and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])


def test_a_run_that_broke_resumes_from_its_last_checkpoint_and_drops_the_later_log_rows(shards, tmp_path, monkeypatch):
    def broken():
        raise MemoryError

    _interrupt_at(monkeypatch, 6, broken)
    with pytest.raises(MemoryError):
        train(shards, tmp_path, "rtvae", TINY + ["train.checkpoint_every=4", "train.steps=8"], say=quiet)
    assert len(rows(tmp_path)) == 6 and torch.load(tmp_path / "checkpoint.pt", weights_only=True)["step"] == 4
    monkeypatch.undo()
    resumed = train(shards, tmp_path, start="resume", say=quiet)
    assert [r["step"] for r in rows(tmp_path)] == [str(n) for n in range(1, 9)]
    assert [float(r["loss"]) for r in rows(tmp_path)[4:]] == pytest.approx([h["loss"] for h in resumed], rel=1e-5)


def test_ctrl_c_lets_the_step_finish_and_the_command_exits_130(shards, tmp_path, monkeypatch):
    # Python's own handler, as in a terminal: a suite started in the background inherits SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _interrupt_at(monkeypatch, 3, lambda: os.kill(os.getpid(), signal.SIGINT))  # a real Ctrl-C in step 4
        result = invoke("train", "--shards", shards, "--out", tmp_path, "--steps", 10, *sets(TINY))
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # Ctrl-C is Python's own again
    finally:
        signal.signal(signal.SIGINT, previous)
    assert result.exit_code == 130, result.output
    assert result.output.strip().splitlines()[-1] == f"{tmp_path / 'checkpoint.pt'}: interrupted at step 4 of 10; " \
                                                     "continue with --resume"
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["step"] == 4


def test_resume_refuses_a_changed_setting_by_name_unless_it_is_set(shards, tmp_path):
    train(shards, tmp_path, "rtvae", TINY + ["train.steps=3"], say=quiet)
    result = invoke("train", "--shards", shards, "--out", tmp_path, "--resume", "--model", "actor")
    assert result.exit_code == 1 and result.output.strip().count("\n") == 0, result.output
    assert "model.model 'rtvae' -> 'actor'" in result.output and "--set" in result.output
    result = invoke("train", "--shards", shards, "--out", tmp_path, "--resume", "--steps", 5,
                    "--set", "train.lr=1e-3", "--set", "model.dropout=0.2")
    assert result.exit_code == 0, result.output
    assert [r["lr"] for r in rows(tmp_path)] == ["0.003"] * 3 + ["0.001"] * 2  # an explicit --set wins ...
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["train_config"]["lr"] == 1e-3 and state["model_config"]["dropout"] == 0.2
    assert state["optimizer"]["param_groups"][0]["lr"] == 1e-3
    changes = json.loads((tmp_path / "config.json").read_text())["changes"]  # ... and is recorded
    assert changes == [{"step": 3, "model.dropout": [0.1, 0.2], "train.steps": [3, 5], "train.lr": [3e-3, 1e-3]}]
    with pytest.raises(PrepareError, match=r"do not fit model.d_model 32 -> 64"):
        train(shards, tmp_path, overrides=["model.d_model=64", "train.steps=6"], start="resume", say=quiet)


def test_tensorboard_events_when_it_is_importable(shards, tmp_path, monkeypatch):
    written = []

    class Writer:
        def __init__(self, log_dir, purge_step):
            written.append(("open", log_dir, purge_step))

        def add_scalar(self, name, value, step):
            written.append((name, step))

        def flush(self):
            pass

        def close(self):
            written.append(("close",))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=Writer))
    said = []
    train(shards, tmp_path, "rtvae", TINY + ["train.validate_every=2", "train.steps=2"], say=said.append)
    assert not [line for line in said if "TensorBoard" in line]
    train(shards, tmp_path, "rtvae", TINY + ["train.steps=3"], start="resume", say=quiet)
    assert written[0] == ("open", str(tmp_path / "tensorboard"), 0)
    assert ("val_rc", 2) in written and ("val_rc", 1) not in written and ("steps_per_s", 1) in written
    assert ("open", str(tmp_path / "tensorboard"), 2) in written and written[-1] == ("close",)  # resumed at 2
    assert ("loss", 3) in written


def test_a_missing_tensorboard_is_said_once(shards, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails
    said = []
    train(shards, tmp_path, "rtvae", TINY + ["train.steps=2"], say=said.append)
    assert [line for line in said if "TensorBoard" in line] == [
        f"no TensorBoard events (tensorboard is not installed; `pip install tensorboard` adds them): the log is "
        f"{tmp_path / 'log.csv'} and {tmp_path / 'loss.png'}"]
    assert not (tmp_path / "tensorboard").exists()


def test_a_progress_bar_on_a_terminal(shards, tmp_path, monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    screen = Terminal()
    monkeypatch.setattr(sys, "stderr", screen)
    train(shards, tmp_path, "rtvae", TINY + ["train.steps=4"], say=quiet, progress=True)
    bar = screen.getvalue()
    assert "4/4 [" in bar and ("step/s" in bar or "s/step" in bar)  # the rate, whichever way round tqdm shows it
    quiet_screen = Terminal()
    monkeypatch.setattr(sys, "stderr", quiet_screen)
    train(shards, tmp_path / "b", "rtvae", TINY + ["train.steps=2"], say=quiet)  # the library is quiet unless asked
    assert quiet_screen.getvalue() == ""


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_device_auto_is_the_cpu_here_and_cuda_is_one_line(shards, tmp_path):
    assert trainer.pick_device("auto") == "cpu"
    for command in (["train", "--shards", shards, "--out", tmp_path / "run", *sets(TINY)],
                    ["generate", "--checkpoint", tmp_path / "none.pt", "--actions", "c097", "--frames", 9, "--out",
                     tmp_path / "run" / "m.npz"]):
        result = invoke(*command, "--device", "cuda")
        assert result.exit_code == 2 and "Error: Invalid value for --device: cuda: no CUDA device is available" in \
            result.output
    assert not (tmp_path / "run").exists()
    result = invoke("train", "--shards", shards, "--out", tmp_path / "run", "--steps", 1, *sets(TINY))
    assert result.exit_code == 0 and json.loads((tmp_path / "run" / "config.json").read_text())["device"] == "cpu"


def test_an_out_that_holds_a_run_is_refused_unless_resumed_or_forced(shards, tmp_path):
    train(shards, tmp_path, "rtvae", TINY + ["train.steps=2"], say=quiet)
    before = (tmp_path / "checkpoint.pt").read_bytes()
    result = invoke("train", "--shards", shards, "--out", tmp_path, "--steps", 3, *sets(TINY))
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
    assert "already holds a run" in result.output and "--resume" in result.output and "--force" in result.output
    assert (tmp_path / "checkpoint.pt").read_bytes() == before  # nothing was overwritten
    for both in (["--resume", "--force"], ["--force", "--resume"]):  # either order: neither wins silently
        result = invoke("train", "--shards", shards, "--out", tmp_path, *both)
        assert result.exit_code == 2 and "--resume continues the run in OUT and --force starts it again" in result.output
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    result = invoke("train", "--shards", shards, "--out", tmp_path, "--steps", 3, "--force", *sets(TINY))
    assert result.exit_code == 0 and [int(r["step"]) for r in rows(tmp_path)] == [1, 2, 3], result.output


def test_sigterm_lets_the_step_finish_and_keeps_a_checkpoint(shards, tmp_path, monkeypatch):
    """SLURM and Kubernetes send SIGTERM before they stop a job: it is taken as Ctrl-C."""
    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        _interrupt_at(monkeypatch, 2, lambda: os.kill(os.getpid(), signal.SIGTERM))  # in step 3
        result = invoke("train", "--shards", shards, "--out", tmp_path, "--steps", 10, *sets(TINY))
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert result.exit_code == 130 and "interrupted at step 3 of 10" in result.output, result.output
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["step"] == 3


def test_a_work_folder_given_for_its_shards_is_named_in_the_error(charades_work, tmp_path):
    result = CliRunner().invoke(cli.main, ["train", "--shards", str(charades_work), "--out", str(tmp_path / "run"),
                                           "--steps", "1"], catch_exceptions=False)
    assert result.exit_code == 1 and result.output.strip().splitlines() == [
        f"Error: {charades_work.resolve() / 'manifest.json'}: no shard manifest; did you mean {charades_work / 'shards'}?"]
    assert not (tmp_path / "run").exists()


def test_a_second_training_into_a_running_ones_folder_is_refused(shards, tmp_path):
    import fcntl

    out = tmp_path / "run"
    out.mkdir()
    fd = os.open(out / trainer.LOCK, os.O_RDWR | os.O_CREAT, 0o644)  # a training of another process holds it
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(PrepareError, match="another training is running in this folder") as refused:
            train(shards, out, "rtvae", TINY + ["train.steps=2"], say=lambda _: None)
        assert "\n" not in str(refused.value)
        assert not (out / trainer.CHECKPOINT).exists() and not (out / trainer.CONFIG).exists()  # nothing written
    finally:
        os.close(fd)
    train(shards, out, "rtvae", TINY + ["train.steps=2"], say=lambda _: None)  # once it has ended
    assert (out / trainer.CHECKPOINT).exists()
