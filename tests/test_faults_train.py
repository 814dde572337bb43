"""Faults of `train` and `distill` (issue "Hardening", the training items): an output that is
a file or holds a model, a batch beyond memory, a learning rate or a loss that is not finite,
a resume with nothing to resume or with other settings. Each is one line on stderr, exit 2,
before any training where it can be known before, and nothing on disk is lost."""

from __future__ import annotations

import json
import math

import pytest
import torch

from test_diffusion import _config
from trajdiffuser.cli import main
from trajdiffuser.diffusion import loop as loop_module
from trajdiffuser.diffusion.distill import DistillConfig, Distiller
from trajdiffuser.diffusion.train import TrainConfig, Trainer
from trajdiffuser.errors import UserError

BIG_BATCH = "100000000"  # ~10 TiB of activations even for the tiny net: beyond any machine


def _train(small_store, out, *extra: str) -> list[str]:
    return ["train", "--data", str(small_store.path), "--out", str(out), "--dims", "8,16", "--steps", "2",
            "--batch", "4", *extra]


def _distill(small_store, teacher, out, *extra: str) -> list[str]:
    return ["distill", "--data", str(small_store.path), "--model", str(teacher), "--out", str(out),
            "--teacher-steps", "2", "--noises", "2", "--steps", "2", "--batch", "4", *extra]


def _error(capsys) -> str:
    """The one error line of a failed command (progress lines aside)."""
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("trajdiffuser: error:")]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.fixture
def no_training(monkeypatch):
    """Any training step or teacher pair fails the test: what is refused must be refused before."""
    def fail(*args, **kwargs):
        raise AssertionError("trained although the run should have been refused before training")
    monkeypatch.setattr(Trainer, "train_step", fail)
    monkeypatch.setattr(Distiller, "make_pairs", fail)
    monkeypatch.setattr(Distiller, "train_step", fail)


@pytest.fixture(scope="module")
def teacher(small_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("faults_teacher") / "m"
    Trainer(_config(small_store, out, steps=4)).run()
    return out


def _distill_config(small_store, teacher, out, **kw) -> DistillConfig:
    base = dict(data=str(small_store.path), teacher=str(teacher), out=str(out), teacher_steps=2, noises=2,
                chunk=4, steps=10, batch=8, lr=3e-3, eval_every=2, checkpoint_every=2, val_every_index=4)
    return DistillConfig(**{**base, **kw})


# --- 1. the output directory ----------------------------------------------------------------

def test_train_refuses_to_overwrite_a_model_or_foreign_files_unless_asked(small_store, tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.json").write_text("my notes")
    (foreign / "loss.png").write_bytes(b"not yours")
    assert main(_train(small_store, foreign)) == 2
    err = _error(capsys)
    assert "model.json" in err and "loss.png" in err and "--overwrite" in err
    assert (foreign / "model.json").read_text() == "my notes" and (foreign / "loss.png").read_bytes() == b"not yours"

    finished = tmp_path / "finished"  # a finished model whose training state was cleaned up
    assert main(_train(small_store, finished)) == 0
    for name in ("train_state.json", "train_state.safetensors"):
        (finished / name).unlink()
    before = (finished / "model.safetensors").read_bytes()
    assert main(_train(small_store, finished, "--seed", "1")) == 2
    assert "--overwrite" in _error(capsys)
    assert (finished / "model.safetensors").read_bytes() == before

    assert main(_train(small_store, finished, "--seed", "1", "--overwrite")) == 0
    assert (finished / "model.safetensors").read_bytes() != before
    assert (finished / "train_state.json").is_file()
    assert main(_train(small_store, foreign, "--overwrite")) == 0
    assert json.loads((foreign / "model.json").read_text())["train"]["step"] == 2
    capsys.readouterr()
    assert main(_train(small_store, foreign, "--overwrite", "--resume")) == 2  # argparse: one or the other


def test_overwrite_replaces_a_run_from_scratch_and_keeps_it_until_the_first_checkpoint(small_store, tmp_path):
    out = tmp_path / "run"
    Trainer(_config(small_store, out, steps=4)).run()
    state = (out / "train_state.json").read_text()
    with pytest.raises(UserError, match="pass --resume"):
        Trainer(_config(small_store, out, steps=4, seed=1))
    again = Trainer(_config(small_store, out, steps=4, seed=1), overwrite=True)
    assert again.step == 0 and (out / "train_state.json").read_text() == state  # nothing replaced yet
    again.run()
    assert json.loads((out / "train_state.json").read_text())["config"]["seed"] == 1


def test_an_out_that_is_a_file_is_refused_before_training(small_store, teacher, tmp_path, capsys, no_training):
    path = tmp_path / "model.txt"
    path.write_text("keep me")
    assert main(_train(small_store, path)) == 2
    assert "not a directory" in _error(capsys)
    assert main(_train(small_store, path / "sub")) == 2  # below a file: cannot be created
    assert "not a directory" in _error(capsys)
    assert main(_distill(small_store, teacher, path)) == 2
    assert "not a directory" in _error(capsys)
    assert path.read_text() == "keep me"


def test_an_out_inside_the_dataset_is_refused_before_training(small_store, teacher, capsys, no_training):
    """train / distill --out naming the store they read, or a folder inside it, would write the
    model's files among the store's: refused, the store untouched."""
    store = small_store.path
    before = sorted(p.relative_to(store) for p in store.rglob("*"))
    for out in (store, store / "model"):
        assert main(_train(small_store, out)) == 2
        assert "inside the dataset" in _error(capsys)
        assert main(_distill(small_store, teacher, out)) == 2
        assert "inside the dataset" in _error(capsys)
    assert sorted(p.relative_to(store) for p in store.rglob("*")) == before


def test_distill_refuses_to_overwrite_a_student_unless_asked(small_store, teacher, tmp_path, capsys):
    out = tmp_path / "student"
    out.mkdir()
    (out / "student.json").write_text("a student someone made")
    assert main(_distill(small_store, teacher, out)) == 2
    assert "student.json" in _error(capsys)
    assert (out / "student.json").read_text() == "a student someone made"
    assert main(_distill(small_store, teacher, out, "--overwrite")) == 0
    assert json.loads((out / "student.json").read_text())["train"]["step"] == 2
    resume = _distill(small_store, teacher, out, "--resume")
    del resume[resume.index("--steps"):resume.index("--batch") + 2]  # options left out: the run's own
    assert main(resume + ["--steps", "3"]) == 0
    train = json.loads((out / "student.json").read_text())["train"]
    assert train["step"] == 3 and train["config"]["batch"] == 4


# --- 2. memory -------------------------------------------------------------------------------

def test_a_batch_beyond_memory_is_refused_before_training(small_store, teacher, tmp_path, capsys, no_training):
    out = tmp_path / "big"
    assert main(_train(small_store, out, "--batch", BIG_BATCH)) == 2
    err = _error(capsys)
    assert f"batch {BIG_BATCH} needs about" in err and "over the limit of" in err and "largest batch" in err
    assert "--batch" not in err  # the library speaks of batch, not of the flag
    assert not out.exists()
    assert main(_distill(small_store, teacher, out, "--batch", BIG_BATCH)) == 2
    assert "over the limit of" in _error(capsys)
    assert not out.exists()


def test_the_memory_limit_is_measured_per_example(small_store, tmp_path, monkeypatch):
    monkeypatch.setattr(loop_module, "memory_limit_bytes", lambda device: 64 * 2**20)
    Trainer(_config(small_store, tmp_path / "ok", batch=8))
    with pytest.raises(UserError, match=r"over the limit of 64\.0 MiB") as info:
        Trainer(_config(small_store, tmp_path / "no", batch=100_000))
    largest = int(str(info.value).rsplit(" ", 1)[1])
    assert 8 < largest < 100_000
    Trainer(_config(small_store, tmp_path / "edge", batch=largest))
    with pytest.raises(UserError, match="largest batch"):
        Trainer(_config(small_store, tmp_path / "edge2", batch=largest + 1))
    assert not (tmp_path / "no").exists()


# --- 3. non-finite training ------------------------------------------------------------------

@pytest.mark.parametrize("lr", ["inf", "-inf", "nan", "0", "-1e-3"])
def test_lr_must_be_a_finite_positive_number(small_store, teacher, tmp_path, capsys, no_training, lr):
    assert main(_train(small_store, tmp_path / "m", f"--lr={lr}")) == 2  # = : argparse takes -inf for a flag
    assert "lr must be a finite number > 0" in _error(capsys)
    assert main(_distill(small_store, teacher, tmp_path / "d", f"--lr={lr}")) == 2
    assert "lr must be a finite number > 0" in _error(capsys)
    with pytest.raises(UserError, match="lr must be"):
        TrainConfig(data="d", out="o", lr=float(lr))
    with pytest.raises(UserError, match="lr must be"):
        DistillConfig(data="d", lr=float(lr))


def test_a_huge_lr_stops_training_without_saving_a_nan_model(small_store, teacher, tmp_path, capsys):
    out = tmp_path / "m"
    assert main(_train(small_store, out, "--lr", "1e30", "--steps", "6")) == 2
    err = _error(capsys)
    assert "diverged at step" in err and ("nan" in err or "inf" in err or "not finite" in err), err
    assert "lr 1e+30" in err and "nothing was saved" in err
    assert not (out / "model.json").exists()
    d = tmp_path / "d"
    assert main(_distill(small_store, teacher, d, "--lr", "1e30", "--steps", "6")) == 2
    assert "diverged at step" in _error(capsys)
    assert not (d / "student.json").exists()


def _finite(net: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in net.parameters())


def test_a_nan_loss_stops_at_its_step_and_keeps_the_last_checkpoint(small_store, tmp_path):
    out = tmp_path / "m"
    trainer = Trainer(_config(small_store, out, steps=10, checkpoint_every=2, eval_every=2))
    trainer.run(stop_after=4)
    saved = {name: (out / name).read_bytes() for name in ("model.safetensors", "model.json", "train_state.json",
                                                          "train_state.safetensors")}
    trainer.train.cond[:] = math.nan  # the data go bad: every loss from here on is NaN
    with pytest.raises(UserError, match="diverged at step 5: the loss is nan .*checkpoint of step 4"):
        trainer.run()
    assert {name: (out / name).read_bytes() for name in saved} == saved
    assert trainer.step == 4 and _finite(trainer.net)  # the bad step was not applied
    resumed = Trainer(_config(small_store, out, steps=10, checkpoint_every=2, eval_every=2), resume=True)
    assert resumed.step == 4 and _finite(resumed.ema.module)


def test_weights_that_are_not_finite_are_never_saved(small_store, tmp_path):
    out = tmp_path / "m"
    trainer = Trainer(_config(small_store, out, steps=10, checkpoint_every=2, eval_every=2))
    trainer.run(stop_after=2)
    before = (out / "model.safetensors").read_bytes()
    with torch.no_grad():
        next(trainer.ema.module.parameters()).fill_(math.inf)
    with pytest.raises(UserError, match="diverged at step 4: the weights are not finite.*checkpoint of step 2"):
        trainer.run()
    assert (out / "model.safetensors").read_bytes() == before


def test_distill_stops_on_a_nan_loss_and_keeps_the_last_checkpoint(small_store, teacher, tmp_path):
    out = tmp_path / "d"
    distiller = Distiller(_distill_config(small_store, teacher, out))
    distiller.make_pairs()
    distiller.run(stop_after=2)
    before = (out / "student.safetensors").read_bytes()
    distiller.train.x0[:] = math.nan
    with pytest.raises(UserError, match="diverged at step 3: the loss is nan .*checkpoint of step 2"):
        distiller.run()
    assert (out / "student.safetensors").read_bytes() == before and _finite(distiller.net)


# --- 4. resume -------------------------------------------------------------------------------

def test_resume_needs_a_run_to_resume(small_store, teacher, tmp_path, capsys, no_training):
    missing = tmp_path / "missing"
    assert main(_train(small_store, missing, "--resume")) == 2
    assert "holds no training run to resume (it does not exist)" in _error(capsys)
    assert not missing.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(_train(small_store, empty, "--resume")) == 2
    assert "(it is empty)" in _error(capsys)
    (empty / "model.json").write_text("{}")  # a model without a training state: nothing to resume either
    assert main(_train(small_store, empty, "--resume")) == 2
    assert "no train_state.json" in _error(capsys)
    assert main(_distill(small_store, teacher, missing, "--resume")) == 2
    assert "holds no distillation run to resume" in _error(capsys)
    assert not missing.exists()


def test_resume_refuses_other_settings_and_records_more_steps(small_store, tmp_path, capsys):
    out = tmp_path / "m"
    assert main(_train(small_store, out)) == 0
    capsys.readouterr()
    before = (out / "train_state.json").read_text()
    for change, field in ((["--lr", "1e-2"], "lr 0.001 (now 0.01)"), (["--batch", "8"], "batch 4 (now 8)"),
                          (["--seed", "5"], "seed 0 (now 5)"), (["--dims", "8,32"], "net {'dims': [8, 16]} (now")):
        assert main(_train(small_store, out, "--resume", *change)) == 2
        err = _error(capsys)
        assert field in err and "only steps may change" in err, err
    assert (out / "train_state.json").read_text() == before  # nothing was changed by the refusals
    # the options left out of a resume are the run's own, not the defaults
    assert main(["train", "--data", str(small_store.path), "--out", str(out), "--resume", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 2
    saved = json.loads((out / "train_state.json").read_text())
    assert saved["config"]["batch"] == 4 and saved["config"]["net"] == {"dims": [8, 16]}
    assert main(_train(small_store, out, "--resume", "--steps", "3", "--json")) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 3
    doc = json.loads((out / "model.json").read_text())
    assert doc["train"]["config"]["steps"] == 3
    assert doc["train"]["steps_changes"] == [{"step": 2, "steps": 3, "was": 2}]
    assert main(_train(small_store, out, "--resume", "--steps", "2")) == 2
    assert "at step 3, beyond steps 2" in _error(capsys)


def test_distill_resume_refuses_another_lr_but_may_extend_steps(small_store, teacher, tmp_path):
    out = tmp_path / "d"
    first = Distiller(_distill_config(small_store, teacher, out, steps=4))
    first.make_pairs()
    first.run()
    with pytest.raises(UserError, match=r"lr 0\.003 \(now 0\.01\)"):
        Distiller(_distill_config(small_store, teacher, out, steps=4, lr=1e-2), resume=True)
    longer = Distiller(_distill_config(small_store, teacher, out, steps=6), resume=True)
    longer.run()
    doc = json.loads((out / "student.json").read_text())
    assert doc["train"]["step"] == 6 and doc["train"]["steps_changes"] == [{"step": 4, "steps": 6, "was": 4}]
