"""Shipped request policies: trained PPO policies as package data in ``policies/weights/`` (plain tensors,
see :func:`policies.sb3.save_policy`), listed with their sha256 checksums and the command that trained them
in ``manifest.json``. Every load verifies the checksum first.

    load_pretrained_policy("ppo-lite-wide-sada-gate")    # or a path to any saved policy file
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from perception.models.pretrained import sha256, verify_file
from perception.utils.io import atomic_write

__all__ = ["DEFAULT_POLICY", "HELD_OUT_SLICE", "policy_names", "load_pretrained_policy", "held_out_reward",
           "register_policy"]

PRETRAINED_DIR = Path(str(resources.files("policies"))) / "weights"
MANIFEST = "manifest.json"
FORMAT = "coopenv-policies/1"
DEFAULT_POLICY = "ppo-lite-wide-sada-gate"
# A small held-out slice (no training scene's seed) on which a shipped policy's mean reward is recorded, so
# that a test can tell that the file loads and acts as it did when it was shipped.
HELD_OUT_SLICE = {"seed": 4243, "episodes": 1, "max_cycles": 16, "budget": "cv2x-7.2"}


def _manifest() -> dict:
    """The manifest of the shipped policies, checked: names mapped to entries with a plain file name and a
    checksum (``ValueError`` naming the manifest otherwise); an empty one if there is none."""
    path = PRETRAINED_DIR / MANIFEST
    if not path.is_file():
        return {"format": FORMAT, "policies": {}}
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: unreadable manifest of shipped policies ({error})") from error
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path}: not a manifest of shipped policies (format {FORMAT!r} expected)")
    if not isinstance(manifest.get("policies"), dict):
        raise ValueError(f"{path}: a manifest of shipped policies maps names to entries under 'policies'")
    for name, entry in manifest["policies"].items():
        if not isinstance(entry, dict) or not all(isinstance(entry.get(key), str) for key in ("file", "sha256")) \
                or not isinstance(entry.get("label", ""), str):
            raise ValueError(f"{path}: the entry of {name!r} needs 'file' and 'sha256' strings (and a string 'label')")
        if Path(entry["file"]).name != entry["file"] or entry["file"] in ("", ".", ".."):
            raise ValueError(f"{path}: file {entry['file']!r} of {name!r} is not a plain file name")
    return manifest


def policy_names() -> list[str]:
    """Names of the shipped policies."""
    return sorted(_manifest()["policies"])


def load_pretrained_policy(name_or_path: str, device: str = "cpu"):
    """A shipped policy by name (checksum verified) or a policy file saved by ``save_policy``."""
    from policies.sb3 import load_policy

    path = Path(name_or_path)
    if path.suffix == ".pt" and path.exists():
        return load_policy(path, device=device)
    policies = _manifest()["policies"]
    if name_or_path not in policies:
        raise ValueError(f"no shipped policy {name_or_path!r} (shipped: {', '.join(sorted(policies)) or 'none'}); "
                         "give a policy file saved by policies.sb3.save_policy instead")
    entry = policies[name_or_path]
    if Path(entry["file"]).name != entry["file"]:
        raise ValueError(f"{PRETRAINED_DIR / MANIFEST}: file {entry['file']!r} of {name_or_path!r} is not a plain "
                         "file name")
    file = verify_file(PRETRAINED_DIR / entry["file"], entry["sha256"])
    policy = load_policy(file, device=device)
    policy.name = entry.get("label", "ppo")
    return policy


def held_out_reward(policy, detector: str) -> float:
    """``policy``'s mean reward on :data:`HELD_OUT_SLICE` with ``detector`` in the default configuration."""
    from policies.compare import evaluate

    return evaluate(policy, detector=detector, **HELD_OUT_SLICE).mean_reward


def register_policy(name: str, file: str | Path, command: str, **details) -> None:
    """Copy a saved policy into the package and record it (name, checksum, training command) in the
    manifest; used when shipping a newly trained policy."""
    import shutil

    source = Path(file)
    PRETRAINED_DIR.mkdir(parents=True, exist_ok=True)
    target = PRETRAINED_DIR / f"{name}.pt"
    if source.resolve() != target.resolve():
        shutil.copyfile(source, target)
    manifest = _manifest()
    manifest["policies"][name] = {"file": target.name, "sha256": sha256(target), "command": command, **details}
    text = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    atomic_write(PRETRAINED_DIR / MANIFEST, lambda handle: handle.write(text))
