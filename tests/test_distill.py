"""The distilled one-step sampler: teacher pairs, training, resume, checkpoints, use in land."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from test_diffusion import _config
from trajdiffuser.cli import main
from trajdiffuser.diffusion import ModelError, TrajDiffuser
from trajdiffuser.diffusion.distill import DISTILLED_DIR, DistillConfig, Distiller, student_forward
from trajdiffuser.diffusion.samplers import sample_ddim
from trajdiffuser.diffusion.train import Trainer
from trajdiffuser.errors import UserError
from trajdiffuser.guidance import LandSettings, land
from trajdiffuser.problem import sample_problem
from trajdiffuser.sampling_plan import ddim_timesteps


@pytest.fixture(scope="module")
def teacher(small_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("teacher") / "m"
    Trainer(_config(small_store, out, steps=40)).run()
    return out


def _distill_config(small_store, teacher_dir, out=None, **kw) -> DistillConfig:
    base = dict(data=str(small_store.path), teacher=str(teacher_dir), out=None if out is None else str(out),
                teacher_steps=3, noises=4, chunk=3, steps=60, batch=16, lr=3e-3, eval_every=10,
                checkpoint_every=10, val_every_index=4)
    return DistillConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def distilled(small_store, teacher, tmp_path_factory):
    """A copy of the teacher with its distilled sampler in the default place (TEACHER/distilled)."""
    model_dir = tmp_path_factory.mktemp("distilled") / "m"
    shutil.copytree(teacher, model_dir)
    distiller = Distiller(_distill_config(small_store, model_dir))
    distiller.make_pairs()
    distiller.run()
    return model_dir, distiller


@pytest.mark.slow
def test_distillation_loss_falls(distilled):
    _, distiller = distilled
    hist = distiller.history
    assert len(hist) == 6
    assert hist[-1]["train_loss"] < 0.8 * hist[0]["train_loss"]
    assert hist[-1]["val_loss"] < hist[0]["val_loss"]
    assert (distiller.out / "loss.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_pairs_are_the_teachers_ddim_samples(distilled):
    model_dir, distiller = distilled
    teacher = TrajDiffuser.load(model_dir)
    with np.load(distiller.out / "pairs" / "chunk_00000.npz") as f:
        x_T, cond, values, x0 = (torch.as_tensor(f[k]) for k in ("x_T", "cond", "values", "x0"))
        index = f["index"]
    assert len(x_T) == 3 * 4 and list(index) == sorted(index)  # 3 problems x 4 noises, in index order
    mask = distiller.mask
    again = sample_ddim(teacher.eps_fn(cond), x_T, teacher.schedule, ddim_timesteps(teacher.schedule.T, 3),
                        inpaint=lambda x: torch.where(mask, values, x), clip_x0=teacher.scaler.clip_x0())
    torch.testing.assert_close(again, x0, rtol=0, atol=1e-5)
    assert torch.equal(x0[:, mask], values[:, mask])  # the boundary values are inpainted


@pytest.mark.slow
def test_interrupted_pairs_resume_by_chunk(distilled):
    _, distiller = distilled
    path = distiller.out / "pairs" / "chunk_00001.npz"
    before = path.read_bytes()
    path.unlink()  # as if the run was killed before this chunk was written
    distiller.make_pairs()
    assert path.read_bytes() == before


@pytest.mark.slow
def test_resume_is_exact(small_store, teacher, tmp_path):
    straight = Distiller(_distill_config(small_store, teacher, tmp_path / "a", steps=20))
    straight.make_pairs()
    straight.run()
    first = Distiller(_distill_config(small_store, teacher, tmp_path / "b", steps=20))
    first.make_pairs()
    first.run(stop_after=10)
    resumed = Distiller(_distill_config(small_store, teacher, tmp_path / "b", steps=20), resume=True)
    assert resumed.step == 10
    resumed.run()
    for (name, a), b in zip(straight.net.state_dict().items(), resumed.net.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(UserError, match="pass --resume"):
        Distiller(_distill_config(small_store, teacher, tmp_path / "b", steps=20))
    with pytest.raises(UserError, match="teacher_steps"):
        Distiller(_distill_config(small_store, teacher, tmp_path / "b", steps=20, teacher_steps=4), resume=True)


@pytest.mark.slow
def test_distilled_samples_shapes_determinism_and_boundary(distilled):
    model = TrajDiffuser.load(distilled[0])
    assert model.student is not None and model.student.teacher_steps == 3
    problem = sample_problem(3, 1)
    a = model.sample(problem, n=3, sampler="distilled", seed=7)
    b = model.sample(problem, n=3, sampler="distilled", seed=7)
    c = model.sample(problem, n=3, sampler="distilled", seed=8)
    assert a.z.shape == (3, 17, 20) and a.t_f.shape == (3,) and a.steps == 1
    np.testing.assert_array_equal(a.z, b.z)
    assert not np.allclose(a.z, c.z)
    np.testing.assert_array_equal(a.z[:, :14, 0], np.broadcast_to(problem.x0, (3, 14)))
    np.testing.assert_array_equal(a.z[:, 0:3, -1], 0.0)
    with pytest.raises(UserError, match="conditioned samples only"):
        model.sample(None, n=2, sampler="distilled")
    with pytest.raises(UserError, match="one step"):
        model.sample(problem, n=2, sampler="distilled", steps=5)


@pytest.mark.slow
def test_a_model_without_a_student_says_how_to_make_one(teacher):
    model = TrajDiffuser.load(teacher)
    assert model.student is None
    with pytest.raises(UserError, match="trajdiffuser distill"):
        model.sample(sample_problem(3, 1), n=2, sampler="distilled")


@pytest.mark.slow
def test_a_stale_or_corrupt_student_is_refused(distilled, tmp_path):
    """A student beside other teacher weights: taken where the model kept the scaled space the
    student draws in (a retrained model before its own distillation, flagged from_teacher
    False), and where it carries its own scaled space (every student distill writes), in which
    it then draws; a student without its own scaler is refused where the space differs; a
    corrupt student file is refused."""
    import dataclasses
    import json

    from safetensors.torch import save_file

    from trajdiffuser.diffusion.checkpoint import file_sha256, read_weights, save_model

    model = TrajDiffuser.load(distilled[0])
    assert model.student.from_teacher and model.student.scaler.sha256() == model.scaler.sha256()
    problem = sample_problem(3, 0)
    before = model.sample(problem, n=3, sampler="distilled", seed=5)
    with torch.no_grad():
        for p in model.net.parameters():
            p.add_(0.01)
    retrained = tmp_path / "retrained"
    shutil.copytree(distilled[0], retrained)
    save_model(retrained, model.net, model.scaler, {})
    kept = TrajDiffuser.load(retrained)
    assert kept.student is not None and not kept.student.from_teacher
    other_space = tmp_path / "other-space"
    shutil.copytree(distilled[0], other_space)
    save_model(other_space, model.net, dataclasses.replace(model.scaler, scale=model.scaler.scale * 1.01), {})
    moved = TrajDiffuser.load(other_space)
    assert not moved.student.from_teacher and moved.student.scaler.sha256() == model.scaler.sha256()
    after = moved.sample(problem, n=3, sampler="distilled", seed=5)
    np.testing.assert_array_equal(after.z, before.z)  # the same draw, in the student's own space
    # a student written before students carried their scaler: bound to the model's space
    student_dir = other_space / DISTILLED_DIR
    weights = {k: v for k, v in read_weights(student_dir / "student.safetensors").items() if not k.startswith("scaler.")}
    save_file(weights, str(student_dir / "student.safetensors"))
    doc = json.loads((student_dir / "student.json").read_text())
    doc.pop("own_scaler")
    doc["weights_sha256"] = file_sha256(student_dir / "student.safetensors")
    (student_dir / "student.json").write_text(json.dumps(doc))
    with pytest.raises(ModelError, match="other teacher weights"):
        TrajDiffuser.load(other_space)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(distilled[0], corrupt)
    (corrupt / DISTILLED_DIR / "student.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ModelError, match="corrupt weights"):
        TrajDiffuser.load(corrupt)


@pytest.mark.slow
def test_land_uses_the_distilled_sampler_when_the_model_has_one(distilled, teacher):
    problem = sample_problem(3, 1)
    outcome = land(problem, TrajDiffuser.load(distilled[0]))
    assert outcome.sampling["sampler"] == "distilled" and outcome.sampling["samples"] == 8
    assert outcome.sampling["steps"] == 1 and outcome.sampling["project"] == 2
    assert len(outcome.scores) == 8
    assert outcome.converged and outcome.result.check.passed
    ddim = land(problem, TrajDiffuser.load(distilled[0]), LandSettings(sampler="ddim"))
    assert ddim.sampling["sampler"] == "ddim" and ddim.sampling["steps"] == 5 and len(ddim.scores) == 8
    without = land(problem, TrajDiffuser.load(teacher))
    assert without.sampling["sampler"] == "ddim"
    with pytest.raises(ValueError, match="cannot sample a composition"):
        LandSettings(sampler="distilled", compose={"energy": "model"}).resolved(TrajDiffuser.load(distilled[0]))


@pytest.mark.slow
def test_distill_cli_and_resume(small_store, teacher, tmp_path, capsys):
    """The command line's distill, refused over a finished run, resumed with --resume: the
    options left out (here the extra store) are the run's own."""
    from trajdiffuser.dataset import GenerateConfig, generate

    extra = tmp_path / "extra"
    generate(GenerateConfig(n=3, seed=11, out=extra, workers=1))
    out = tmp_path / "cli_student"
    common = ["distill", "--data", str(small_store.path), "--model", str(teacher), "--out", str(out)]
    args = common + ["--extra-data", str(extra), "--teacher-steps", "2", "--noises", "2", "--steps", "4",
                     "--batch", "4", "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["step"] == 4 and (out / "student.safetensors").is_file()
    assert main(args) == 2
    assert "pass --resume" in capsys.readouterr().err
    assert main(common + ["--steps", "6", "--resume", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 6
    assert main(["sample", "--model", str(teacher), "--problem", "none.json", "--sampler", "distilled",
                 "--n", "2", "--out", str(tmp_path / "s.npz")]) == 2


@pytest.mark.slow
def test_defect_loss_is_zero_on_solutions_and_order_one_on_straight_lines(small_store, teacher):
    """DefectLoss measures each state group in units of the straight-line guess's mean defect."""
    from trajdiffuser.diffusion.distill import DefectLoss
    from trajdiffuser.evaluate.metrics import straight_line_guess

    model = TrajDiffuser.load(teacher)
    rec = small_store.read("converged", fields=["z", "t_f"])
    problems = small_store.problems("converged")
    loss = DefectLoss(model.scaler, problems, torch.device("cpu"))
    assert set(loss.group_scales) == {"r", "v", "q", "omega", "m"} and min(loss.group_scales.values()) > 0
    solutions = model.scaler.encode(rec["z"][:8], rec["t_f"][:8])
    assert float(loss(solutions)) < 1e-4  # optimizer solutions meet the dynamics (float32 scaling aside)
    guesses = [straight_line_guess(p) for p in problems[:8]]
    lines = model.scaler.encode(np.stack([g.z for g in guesses]), np.array([g.t_f for g in guesses]))
    assert 0.2 < float(loss(lines)) < 20.0


@pytest.mark.slow
def test_physics_distillation_lowers_the_students_defects(small_store, distilled, tmp_path):
    """Fine-tuned from the plain student with the defect loss (init_from: its weights and its
    pairs), the student's samples meet the dynamics better than the plain student's."""
    from trajdiffuser.diffusion.distill import DefectLoss

    model_dir, plain = distilled
    tuned = Distiller(_distill_config(small_store, model_dir, tmp_path / "physics", steps=40, lr=1e-3,
                                      physics=1.0, init_from=str(plain.out), ema_decay=0.9))
    for a, b in zip(tuned.net.state_dict().values(), plain.ema.module.state_dict().values()):
        assert torch.equal(a, b)  # starts from the plain student
    tuned.make_pairs()
    assert not (tmp_path / "physics" / "pairs").exists()  # the plain run's pairs serve
    tuned.run()
    loss = DefectLoss(TrajDiffuser.load(model_dir).scaler, tuned.problems, torch.device("cpu"))
    plain.load_pairs()
    pairs = plain.val
    x = torch.where(plain.mask, pairs.values, pairs.x_T)

    def defect(net):
        with torch.no_grad():
            return float(loss(torch.where(plain.mask, pairs.values, student_forward(net.eval(), x, pairs.cond))))
    assert defect(tuned.ema.module) < 0.7 * defect(plain.ema.module)
    doc = json.loads((tmp_path / "physics" / "student.json").read_text())
    assert doc["physics"]["weight"] == 1.0 and doc["physics"]["group_scales"]["omega"] > 0
    with pytest.raises(UserError, match="physics"):
        Distiller(_distill_config(small_store, model_dir, tmp_path / "physics", steps=40, physics=0.5,
                                  init_from=str(plain.out)), resume=True)
    # a fine-tune of the fine-tune finds the pairs of the run they came from
    again = Distiller(_distill_config(small_store, model_dir, tmp_path / "physics2", physics=1.0,
                                      init_from=str(tmp_path / "physics")))
    assert again.pairs_dir == plain.out / "pairs"


@pytest.mark.slow
def test_t_f_weight_scales_the_t_f_rows_error(small_store, distilled, tmp_path):
    from trajdiffuser.diffusion.representation import TF_ROW

    model_dir, plain = distilled
    weighted = Distiller(_distill_config(small_store, model_dir, tmp_path / "w", t_f_weight=50.0,
                                         init_from=str(plain.out)))
    weighted.load_pairs()
    pairs, net = weighted.val, plain.ema.module.eval()
    with torch.no_grad():
        pred = student_forward(net, torch.where(plain.mask, pairs.values, pairs.x_T), pairs.cond)
        w = (~plain.mask).float().expand_as(pred).clone()
        w[:, TF_ROW] *= 50.0
        expected = ((pred - pairs.x0) ** 2 * w).sum() / w.sum()
        torch.testing.assert_close(weighted.loss_on(net, pairs), expected)
        assert not torch.isclose(plain.loss_on(net, pairs), expected)


def test_optimum_t_f_weight_scales_the_t_f_row_of_the_optimum_term_only(small_store, distilled, tmp_path):
    """optimum_t_f_weight W: the t_f row of the MSE to the optimizer's solution W-fold, the
    MSE to the teacher as t_f_weight makes it (where the teacher's t_f is biased, the
    optimum's is the one to learn)."""
    from trajdiffuser.diffusion.representation import TF_ROW

    model_dir, plain = distilled
    run = Distiller(_distill_config(small_store, model_dir, tmp_path / "otf", optimum_weight=2.0,
                                    optimum_t_f_weight=30.0, init_from=str(plain.out)))
    run.load_pairs()
    pairs, net = run.train, plain.ema.module.eval()
    assert pairs.has_optimum.any()
    with torch.no_grad():
        pred = student_forward(net, torch.where(plain.mask, pairs.values, pairs.x_T), pairs.cond)
        w = (~plain.mask).float().expand_as(pred)
        teacher = ((pred - pairs.x0) ** 2 * w).sum() / w.sum()
        w_opt = w.clone()
        w_opt[:, TF_ROW] *= 30.0
        w_opt = w_opt * pairs.has_optimum.view(-1, 1, 1).float()
        optimum = ((pred - pairs.optimum) ** 2 * w_opt).sum() / w_opt.sum()
        torch.testing.assert_close(run.loss_on(net, pairs), teacher + 2.0 * optimum)
    assert json.loads((plain.out / "student.json").read_text()).get("optimum_t_f_weight") is None


@pytest.mark.slow
def test_the_pair_problems_are_fixed_when_the_first_chunk_is_written(small_store, distilled):
    """A later change of what counts as feasible must not remap chunks to other problems: the
    list saved with the pairs' identity is the one a later run uses."""
    model_dir, plain = distilled
    path = plain.out / "pairs" / "identity.json"
    saved = json.loads(path.read_text())
    assert saved["problem_indices"] == [int(i) for i in plain.index]
    shortened = dict(saved, problem_indices=saved["problem_indices"][1:])  # as if problem 0 had been
    path.write_text(json.dumps(shortened))                               # dropped when they were drawn
    try:
        again = Distiller(_distill_config(small_store, model_dir, steps=60), resume=True)
        assert [int(i) for i in again.index] == shortened["problem_indices"]
    finally:
        path.write_text(json.dumps(saved))


@pytest.mark.slow
def test_optimum_weight_pulls_the_student_to_the_optimizers_solutions(small_store, distilled, tmp_path):
    """optimum_weight > 0: each pair whose problem converged in the store also pays its MSE to
    that solution (scaled like the model's images); a fine-tune with it moves toward them."""
    model_dir, plain = distilled
    tuned = Distiller(_distill_config(small_store, model_dir, tmp_path / "opt", steps=80, lr=1e-3, ema_decay=0.9,
                                      optimum_weight=5.0, init_from=str(plain.out)))
    tuned.load_pairs()
    pairs = tuned.train  # the fit: 80 steps on a 10-problem store do not generalize
    converged = small_store.read("converged", fields=["index", "z", "t_f"])
    assert pairs.has_optimum.any()
    # the optimum of a pair is its problem's solution: it holds the pair's boundary values
    mask = plain.mask.expand_as(pairs.values)
    have = pairs.has_optimum
    torch.testing.assert_close(pairs.optimum[have][mask[have]], pairs.values[have][mask[have]], atol=1e-4, rtol=0)
    every = small_store.read(None, fields=["index"])["index"]
    _, has = tuned.cache.optima_of(small_store, every, tuned.device)  # only the problems that converged have one
    assert has.tolist() == np.isin(every, converged["index"]).tolist() and not has.all()

    def optimum_mse(net):
        with torch.no_grad():
            pred = student_forward(net.eval(), torch.where(plain.mask, pairs.values, pairs.x_T), pairs.cond)
        w = (~plain.mask).float().expand_as(pred) * have.view(-1, 1, 1).float()
        return float(((pred - pairs.optimum) ** 2 * w).sum() / w.sum())
    before = optimum_mse(plain.ema.module)
    with torch.no_grad():
        base = plain.loss_on(plain.ema.module.eval(), pairs)
        torch.testing.assert_close(tuned.loss_on(plain.ema.module.eval(), pairs),
                                   base + 5.0 * torch.tensor(before), rtol=1e-4, atol=1e-6)
    tuned.run()
    assert optimum_mse(tuned.ema.module) < 0.8 * before
    assert json.loads((tmp_path / "opt" / "student.json").read_text())["optimum_weight"] == 5.0


def test_the_shipped_student_draws_near_the_dynamics_and_the_optimal_t_f():
    """The package's student (land's sampler) on held-out problems of seed 2 (training: seed 1):
    every state group's mean defect well below the straight-line guess's and t_f near the
    optimizer's. Bounds looser than the issue's (<= 0.25, 10 %) for 4 problems x 4 samples;
    docs/benchmarks.md has the 20 x 10 measurement."""
    from trajdiffuser.evaluate.metrics import STATE_GROUPS, group_violations, node_defects, straight_line_guess
    from trajdiffuser.optimizer import solve

    model = TrajDiffuser.load()
    problems = [p for p in (sample_problem(2, i) for i in range(8)) if p.infeasibility_reason() is None][:4]
    drawn, line, t_f_errors = {g: [] for g in STATE_GROUPS}, {g: [] for g in STATE_GROUPS}, []
    for p in problems:
        s = model.sample(p, n=4, sampler="distilled", seed=0)
        guess = straight_line_guess(p)
        for g, v in group_violations(node_defects(guess.z, guess.t_f, p)).items():
            line[g].append(np.mean(v))
        for z, t_f in zip(s.z, s.t_f):
            for g, v in group_violations(node_defects(z, t_f, p)).items():
                drawn[g].append(np.mean(v))
        result = solve(p)
        if result.converged:
            t_f_errors.append(abs(np.median(s.t_f) - result.t_f) / result.t_f)
    ratios = {g: np.mean(drawn[g]) / np.mean(line[g]) for g in STATE_GROUPS}
    assert all(r < 0.45 for r in ratios.values()), ratios
    assert len(t_f_errors) >= 3 and np.median(t_f_errors) < 0.15, t_f_errors


@pytest.mark.slow
def test_extra_stores_join_the_pairs_with_their_own_optima(small_store, distilled, tmp_path):
    from trajdiffuser.dataset import GenerateConfig, TrajectoryStore, generate
    from trajdiffuser.problem import Distribution

    model_dir, plain = distilled
    corner = tmp_path / "corner"
    generate(GenerateConfig(n=5, seed=11, out=corner, workers=1,
                            distribution=Distribution.from_dict({"T_max": (9.0, 10.0), "delta_max_deg": (80.0, 90.0)})))
    extra = TrajectoryStore.open(corner)
    config = _distill_config(small_store, model_dir, tmp_path / "mixed", steps=10, optimum_weight=1.0,
                             init_from=str(plain.out), extra_data=(str(corner),))
    mixed = Distiller(config)
    mixed.make_pairs()
    assert len(list((tmp_path / "mixed" / "pairs-extra").glob("*/chunk_*.npz"))) == mixed.cache.n_chunks(mixed.sources[1])
    mixed.load_pairs()
    n_pairs = (len(plain.problems) + len(mixed.sources[1].problems)) * config.noises
    assert len(mixed.train) + len(mixed.val) == n_pairs
    # an extra pair's optimum is its own store's solution: it holds the corner problem's T_max condition
    corner_conv = extra.read("converged", fields=["index"])["index"]
    assert mixed.train.has_optimum.sum() + mixed.val.has_optimum.sum() == config.noises * (
        len(small_store.read("converged", fields=["index"])["index"]) + len(corner_conv))
    mixed.run()
    # a resume with another extra store is refused
    with pytest.raises(UserError, match="extra_fingerprints"):
        Distiller(_distill_config(small_store, model_dir, tmp_path / "mixed", steps=20, optimum_weight=1.0,
                                  init_from=str(plain.out)), resume=True)
