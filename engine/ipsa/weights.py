"""IPSA weights files: the network in half precision with what rebuilds it, loadable with
``torch.load(weights_only=True)``. The runtime stage, the evaluation and the training
command all read and write them through here."""

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from .model import IPSANet, NetSpec


def save_weights(net: IPSANet, path: Path, meta: dict[str, Any]) -> None:
    """Weights in half precision with what rebuilds the net; loadable with weights_only=True."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu() for k, v in net.state_dict().items()
    }
    tmp = path.with_suffix(".tmp")
    torch.save({"format": "yingzao-ipsa", "version": 1, "spec": net.spec.to_dict(), "state": state, "meta": meta}, tmp)
    os.replace(tmp, path)


def load_weights(path: Path, device: str = "cpu") -> tuple[IPSANet, dict[str, Any]]:
    """(the network in eval mode, its meta) from a file written by :func:`save_weights`.

    Raises ValueError naming the file when it is not IPSA weights."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        raise ValueError(f"cannot read IPSA weights from {path}: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != "yingzao-ipsa":
        raise ValueError(f"{path} is not an IPSA weights file (written by python -m engine.ipsa.train)")
    net = IPSANet(NetSpec(**payload["spec"]))
    state = {_current_key(k): v.float() if v.is_floating_point() else v for k, v in payload["state"].items()}
    net.load_state_dict(state)
    return net.to(device).eval(), payload.get("meta", {})


def _current_key(key: str) -> str:
    """Files from before the encoder choice keep the scratch encoder at the top level."""
    return f"encoder.{key}" if key.split(".", 1)[0] in ("stem", "layer1", "layer2", "layer3") else key
