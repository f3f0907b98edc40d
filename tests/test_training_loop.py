"""The training loop both stacks run (cotdrive_jax/training): resume after an interruption
and after kill -9 equals an uninterrupted run (rows, best, state), the NaN stop, the
metrics log's trimming and checks, and checkpoint layouts (refused when foreign, the
student LM's pre-marker checkpoints restored).

A toy task (one weight fitted by Adam to y = 3x, batch k drawn from seed k) keeps every
run to seconds; tests/test_train.py and tests/test_lm_finetune.py run the real stacks.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# The toy task, as source: this module runs it, and so does the killed subprocess.
TOY = textwrap.dedent('''
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax

    from cotdrive_jax.training import loop
    from cotdrive_jax.training.checkpoints import RunCheckpoints

    TX = optax.adam(0.1)


    class Toy(loop.TrainTask):
        """w fitted to y = 3x; batch k is a function of k; NaN loss at step `nan_at`
        (1-based), an exception before step `fail_at`'s batch."""

        def __init__(self, spe=4, nan_at=None, fail_at=None):
            self.spe, self.nan_at, self.fail_at = spe, nan_at, fail_at

        def next_batch(self, step):
            if step == self.fail_at:
                raise RuntimeError(f"interrupted before step {step + 1}")
            x = np.random.default_rng(step).normal(size=8).astype(np.float32)
            return {"x": x, "y": 3 * x}

        def train_step(self, state, batch, step):
            def loss(w):
                return jnp.mean((w * batch["x"] - batch["y"]) ** 2)

            value, grad = jax.value_and_grad(loss)(state["w"])
            updates, opt = TX.update(grad, state["opt"], state["w"])
            value = float("nan") if step + 1 == self.nan_at else float(value)
            return ({"w": optax.apply_updates(state["w"], updates), "opt": opt},
                    {"loss": value, "grad_norm": float(abs(grad))})

        def train_row(self, step, means):
            return {**means, "lr": 0.1}

        def epoch_of(self, step):
            return (step - 1) // self.spe + 1

        def validate(self, state, step):
            return {"loss": float(abs(state["w"] - 3.0)), "w": float(state["w"])}

        def score(self, values):
            return values["loss"]

        def best_tree(self, state):
            return {"w": state["w"]}

        def checkpoint_meta(self, step):
            return {"position": step}


    def initial():
        w = jnp.zeros((), jnp.float32)
        return {"w": w, "opt": TX.init(w)}


    PLAN = loop.Plan(total_steps=10, steps_per_epoch=4, row_every=2, ckpt_every=3,
                     best_metric="loss", progress=False, desc="toy")


    def run(workdir, task=None, plan=PLAN, **ckpt):
        return loop.run(task or Toy(), initial(), workdir=workdir,
                        ckpts=RunCheckpoints(workdir, **ckpt), plan=plan)
''')
toy: dict = {}
exec(compile(TOY, "<toy>", "exec"), toy)  # noqa: S102 - the source above


def rows(workdir: Path) -> list[dict]:
    from cotdrive_jax.training.metrics_log import MetricsLog

    return MetricsLog.read(workdir / "metrics.jsonl")


def steps_of(workdir: Path, split: str) -> list[int]:
    return [r["step"] for r in rows(workdir) if r.get("split") == split]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """(workdir, result) of the uninterrupted toy run."""
    work = tmp_path_factory.mktemp("toy") / "ref"
    return work, toy["run"](work)


def test_uninterrupted_run_rows_best_and_checkpoints(reference):
    from cotdrive_jax.training.checkpoints import LAYOUT, RunCheckpoints

    work, result = reference
    assert result.step == 10 and result.start is None and result.steps_run == 10
    assert steps_of(work, "train") == [2, 4, 6, 8, 10]
    assert steps_of(work, "val") == [4, 8, 10]  # epoch ends and the last step
    assert float(result.state["w"]) == pytest.approx(rows(work)[-1]["w"])
    val = [r for r in rows(work) if r["split"] == "val"]
    assert result.meta["best_step"] == min(val, key=lambda r: r["loss"])["step"]
    assert [r["best"] for r in val][0] is True and (work / "best").is_dir()
    ck = RunCheckpoints(work)
    assert ck.latest.all_steps() == [8, 9, 10]  # keep 3 of 3, 4, 6, 8, 9, 10
    meta = ck.meta(10)
    assert meta["step"] == 10 and meta["layout"] == LAYOUT and meta["position"] == 10
    ck.close()
    assert (work / "tb").is_dir()


@pytest.mark.parametrize("flat", [False, True])
def test_interrupted_run_resumes_as_if_never_stopped(reference, tmp_path, flat):
    """Stopped before step 10 (the newest checkpoint is step 9, whose log accumulators
    hold step 9's metrics) plus a torn last line: the resumed run's rows, best and
    state are the uninterrupted run's."""
    ref, ref_result = reference
    work = tmp_path / "w"
    with pytest.raises(RuntimeError, match="interrupted before step 10"):
        toy["run"](work, toy["Toy"](fail_at=9), flat=flat)
    with open(work / "metrics.jsonl", "a") as f:
        f.write('{"step": 10, "split": "tr')  # a kill mid-write
    result = toy["run"](work, flat=flat)
    assert result.start == 9 and result.steps_run == 1
    assert rows(work) == rows(ref)  # no step twice, none missing, the same numbers
    assert float(result.state["w"]) == float(ref_result.state["w"])
    assert result.meta == ref_result.meta


def test_killed_run_resumes_as_if_never_stopped(reference, tmp_path):
    """kill -9 right after step 6's (background) save, in a subprocess; then resumed."""
    ref, ref_result = reference
    work = tmp_path / "killed"
    script = tmp_path / "toy.py"
    script.write_text(TOY + textwrap.dedent("""
        import dataclasses, sys
        plan = dataclasses.replace(PLAN, kill_at_step=int(sys.argv[2]))
        run(sys.argv[1], plan=plan, async_save=True)
    """))
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(script), str(work), "6"], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert max(steps_of(work, "train")) == 6
    result = toy["run"](work, async_save=True)
    assert result.start in (3, 4, 6)  # 6 unless its save was still in flight
    assert rows(work) == rows(ref)
    assert float(result.state["w"]) == float(ref_result.state["w"])


def test_non_finite_loss_stops_before_saving_and_resumes(reference, tmp_path):
    from cotdrive_jax.training.loop import NonFiniteLoss

    ref, _ = reference
    work = tmp_path / "nan"
    with pytest.raises(NonFiniteLoss, match=r"non-finite loss at step 5 \(step 5\): "
                                            r"loss=nan, grad_norm=.*checkpoints \(step 4\)"):
        toy["run"](work, toy["Toy"](nan_at=5))
    assert steps_of(work, "error") == [5] and max(steps_of(work, "train")) == 4
    toy["run"](work)  # without the NaN: from step 4, as if it had never happened
    assert rows(work) == rows(ref)


def test_metrics_log_checks_rows_before_cutting(tmp_path):
    from cotdrive_jax.training.metrics_log import MetricsLog

    path = tmp_path / "metrics.jsonl"
    lines = [{"step": s, "kind": "train", "loss": 1.0} for s in (1, 2, 3)]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines[:2]) + '{"kind": "val"}\n'
                    + json.dumps(lines[2]) + "\n")
    before = path.read_bytes()

    def check(row):
        return [k for k in ("step", "loss") if k not in row]

    with pytest.raises(ValueError, match=r"metrics.jsonl:3: not a metrics record of me "
                                         r"\(field 'step', 'loss' missing"):
        MetricsLog(tmp_path, resume_step=2, split_key="kind", check=check, owner="me")
    assert path.read_bytes() == before  # nothing cut
    path.write_text(path.read_text().replace('{"kind": "val"}\n', "not json\n"))
    with pytest.raises(ValueError, match=r"metrics.jsonl:3: not a JSON record"):
        MetricsLog(tmp_path, resume_step=2, check=check)
    path.write_text("".join(json.dumps(r) + "\n" for r in lines))
    log = MetricsLog(tmp_path, resume_step=2, split_key="kind", check=check)
    log.write({"step": 3, "kind": "val", "loss": np.float32(0.5)})
    log.close()
    assert [(r["step"], r["kind"]) for r in MetricsLog.read(path)] == [(1, "train"),
                                                                      (2, "train"), (3, "val")]
    MetricsLog(tmp_path, resume_step=None).close()  # a fresh run: an empty file
    assert path.read_text() == ""


def test_checkpoint_layouts(tmp_path, monkeypatch):
    """A checkpoint of another layout is refused, naming it; one written by the student
    LM's former Checkpoints class (no layout marker; leaves + meta) restores."""
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from cotdrive_jax.training import checkpoints
    from cotdrive_jax.training.checkpoints import RunCheckpoints, abstract

    state = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2)), jnp.zeros(()))}
    monkeypatch.setattr(checkpoints, "LAYOUT", "someone-else/7")
    ck = RunCheckpoints(tmp_path / "other", flat=True)
    ck.save(1, state, None, {})
    monkeypatch.undo()
    with pytest.raises(ValueError, match=r"other/checkpoints \(step 1\): a checkpoint of "
                                         r"layout 'someone-else/7'"):
        ck.restore(1, abstract(state), None)
    ck.close()

    old = tmp_path / "old"  # the former lm.finetune.Checkpoints, verbatim in effect
    mngr = ocp.CheckpointManager((old / "checkpoints").resolve(), options=ocp.
                                 CheckpointManagerOptions(max_to_keep=2, create=True))
    leaves = {f"{i:05d}": x for i, x in enumerate([state["a"], *state["b"]])}
    mngr.save(4, args=ocp.args.Composite(state=ocp.args.StandardSave(leaves), meta=ocp.args.
                                         JsonSave({"step": 4, "epoch": 1, "batch": 0,
                                                   "fingerprint": "f"})), force=True)
    mngr.wait_until_finished()
    mngr.close()
    ck = RunCheckpoints(old, flat=True, async_save=True)
    got, meta = ck.restore(ck.latest_step(), abstract(state), None)
    ck.close()
    assert meta["fingerprint"] == "f" and "layout" not in meta
    np.testing.assert_array_equal(got["b"][0], state["b"][0])
    np.testing.assert_array_equal(got["a"], state["a"])
    wrong = {"a": jnp.arange(4.0), "b": state["b"]}
    ck = RunCheckpoints(old, flat=True)
    with pytest.raises(ValueError, match=r"old/checkpoints \(step 4\): cannot restore this "
                                         r"checkpoint .*stored shape: \(3,\)"):
        ck.restore(4, abstract(wrong), None)
    ck.close()
