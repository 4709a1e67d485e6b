"""Diagnostics of an update as the flat scalars a logger takes."""

from __future__ import annotations

from tensordict import TensorDictBase

__all__ = ["flatten_diagnostics"]


def flatten_diagnostics(diagnostics: TensorDictBase, *, prefix: str = "") -> dict[str, float]:
    """Scalars for a logger: ``"agents/kl/0"``, ``"critic/loss_reward_critic"``, ``"order/0"``...

    Nested keys are joined with ``"/"``; an entry of several values gets one
    scalar per element, suffixed with its index.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> diag = TensorDict({"order": torch.tensor([1, 0]), "critic": {"loss": torch.tensor(0.5)}})
        >>> flatten_diagnostics(diag)
        {'order/0': 1.0, 'order/1': 0.0, 'critic/loss': 0.5}
    """
    out = {}
    for key, value in diagnostics.items(include_nested=True, leaves_only=True):
        name = prefix + "/".join(key if isinstance(key, tuple) else (key,))
        value = value.detach().float().reshape(-1).cpu()
        if value.numel() == 1:
            out[name] = value.item()
        else:
            for i, v in enumerate(value.tolist()):
                out[f"{name}/{i}"] = v
    return out
