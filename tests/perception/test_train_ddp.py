"""Detector training under torch DDP: two gloo processes started by torchrun compute what one process
computes with the doubled batch, only rank 0 writes, and a killed run resumes."""

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from perception.training.distributed import process_group
from perception.training.train import Trainer
from tests.perception.test_train import compressed_preset, recording, settings  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parents[2]
# max fusion with a channel compressor (synchronised batch norms there too, and its reconstruction term),
# validation (rank 0's score decides), a checkpoint every step; one epoch of 3 global batches of 4.
OPTIONS = dict(fusion="max", epochs=1, epoch_size=12, checkpoint_every=1, reconstruction_weight=0.5,
               val_frames=2)
KILLED_AT = 3  # the 3rd step dies: the run resumes from batch 2


def _writes_under(folder: Path) -> list[str]:
    """The paths under ``folder`` this process opens for writing, creates, renames or removes from now on
    (an audit hook, so nothing escapes it: torch.save, TensorBoard, atomic renames)."""
    written: list[str] = []
    changes = {"os.mkdir": 0, "os.rename": 1, "os.remove": 0, "os.rmdir": 0}  # event: argument naming the path

    def hook(event: str, args: tuple) -> None:
        if event == "open":
            mode, flags = args[1], args[2]
            writing = any(c in mode for c in "wax+") if mode else bool(flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
            path = args[0] if writing else None
        else:
            path = args[changes[event]] if event in changes else None
        if path is not None and not isinstance(path, int) and os.fsdecode(path).startswith(str(folder)):
            written.append(os.fsdecode(path))

    sys.addaudithook(hook)
    return written


def _dying_at(call: int):
    """Trainer._loss that raises KeyboardInterrupt (a kill) in its ``call``-th call, on every rank alike."""
    original, calls = Trainer._loss, {"n": 0}

    def loss(self, batch):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return original(self, batch)

    return loss


def _keeping_first_gradients(store: dict):
    """Trainer._backward that also keeps the (summed) gradients of the first step in ``store``."""
    original = Trainer._backward

    def backward(self, loss, outputs):
        original(self, loss, outputs)
        if not store:
            store.update({n: p.grad.clone() for n, p in self.detector.named_parameters() if p.grad is not None})

    return backward


def _worker(data: str, preset: str, out: str, dump: str) -> None:
    """One torchrun process: a whole run in ``out``/whole (keeping its first step's gradients), then one killed in
    step KILLED_AT and resumed in ``out``/resumed; saves this rank's results to ``dump``/rank<r>.pt."""
    written = _writes_under(Path(out))
    gradients: dict = {}
    Trainer._backward = _keeping_first_gradients(gradients)
    with process_group("cpu") as ranks:
        whole = Trainer(settings(data, preset, Path(out) / "whole", val=data, **OPTIONS))
        whole.fit()
        resumed_settings = settings(data, preset, Path(out) / "resumed", val=data, **OPTIONS)
        original, Trainer._loss = Trainer._loss, _dying_at(KILLED_AT)
        with contextlib.suppress(KeyboardInterrupt):
            Trainer(resumed_settings).fit()
        Trainer._loss = original
        resumed = Trainer(resumed_settings)
        summary = resumed.fit()
    torch.save({"whole": whole.detector.state_dict(), "resumed": resumed.detector.state_dict(),
                "gradients": gradients, "summary": summary, "written": sorted(set(written))},
               Path(dump) / f"rank{ranks.rank}.pt")


def _relative_difference(got: dict, want: dict, reference: dict | None = None) -> float:
    """|got - want| / |want - reference| over all floating tensors (reference None: / |want|)."""
    keys = [k for k, v in want.items() if v.is_floating_point()]
    flat = [torch.cat([d[k].flatten().double() for k in keys]) for d in (got, want)]
    scale = flat[1] if reference is None else flat[1] - torch.cat([reference[k].flatten().double() for k in keys])
    return float((flat[0] - flat[1]).norm() / scale.norm())


def test_two_processes_train_like_one_with_the_doubled_batch(recording, compressed_preset, tmp_path,  # noqa: F811
                                                             monkeypatch):
    """Both ranks end with the same weights, those of one process with the doubled batch: the first step's
    gradients agree to float rounding, and so, looser, do the weights after 3 steps (where rounding flips a
    ReLU or a max, a gradient element jumps, and Adam's steps magnify that); a killed DDP run resumes exactly;
    only rank 0 writes."""
    out, dump = tmp_path / "ddp", tmp_path / "dump"
    dump.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "tests.perception.test_train_ddp", str(recording), compressed_preset, str(out),
                           str(dump)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-4000:]
    assert "resuming" in done.stderr
    ranks = [torch.load(dump / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    for key in ("whole", "resumed", "gradients"):
        for name, value in ranks[0][key].items():
            torch.testing.assert_close(ranks[1][key][name], value, rtol=0, atol=0)
    for name, value in ranks[0]["whole"].items():  # resumed exactly
        torch.testing.assert_close(ranks[0]["resumed"][name], value, rtol=0, atol=0)

    gradients: dict = {}
    monkeypatch.setattr(Trainer, "_backward", _keeping_first_gradients(gradients))
    single = Trainer(settings(recording, compressed_preset, tmp_path / "one", val=str(recording),
                              **{**OPTIONS, "batch_size": 4}))
    initial = {k: v.clone() for k, v in single.detector.state_dict().items()}
    expected = single.fit()
    assert set(ranks[0]["gradients"]) == set(gradients)
    # measured: 5e-4 and 0.02; per-rank batch norms or per-rank loss normalisation give > 0.7 and > 0.14
    assert _relative_difference(ranks[0]["gradients"], gradients) < 0.02
    assert _relative_difference(ranks[0]["whole"], single.detector.state_dict(), initial) < 0.07
    summary = ranks[0]["summary"]
    assert summary["world_size"] == 2 and expected["world_size"] == 1 and summary["steps"] == expected["steps"] == 3
    assert summary["history"][0]["loss"] == pytest.approx(expected["history"][0]["loss"], rel=1e-2)  # 3e-3 seen

    assert ranks[1]["written"] == []  # rank 1 writes nothing; rank 0 every file of both runs
    for run in ("whole", "resumed"):
        folder = out / run
        written = {Path(p).relative_to(folder).parts[0] for p in ranks[0]["written"] if folder in Path(p).parents}
        assert {"settings.json", "state.pt", "best.pt", "summary.json", "tensorboard"} <= written
    with pytest.raises(ValueError, match="run of 2 processes"):
        Trainer(settings(recording, compressed_preset, out / "whole", val=str(recording), **OPTIONS)).fit()


if __name__ == "__main__":
    _worker(*sys.argv[1:])
