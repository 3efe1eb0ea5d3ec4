"""``set_keys`` for the library's TensorDict modules, after TorchRL's ``LossModule`` convention."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, _unravel_key_to_tuple, unravel_key


class KeyedModuleMixin:
    """Gives a module with a dataclass ``_AcceptedKeys`` its ``tensor_keys`` and ``set_keys``.

    The module keeps its keys in ``self._tensor_keys`` and recomputes its ``in_keys`` /
    ``out_keys`` in ``_update_keys()``.
    """

    @property
    def tensor_keys(self):
        return self._tensor_keys

    def set_keys(self, **kwargs: NestedKey):
        """Renames keys (fields of ``_AcceptedKeys``); returns the module."""
        fields = list(self._AcceptedKeys.__dataclass_fields__)
        for key in kwargs:
            if key not in fields:
                raise ValueError(
                    f"{type(self).__name__}.set_keys: {key!r} is not an accepted key; expected one of {fields}"
                )
        for key, value in kwargs.items():
            setattr(self._tensor_keys, key, unravel_key(value))
        self._update_keys()
        return self


def key_tuple(key: NestedKey) -> tuple[str, ...]:
    """``key`` as the tuple of strings that :func:`read_entry` and :func:`write_entry` take."""
    return _unravel_key_to_tuple(key)


def direct_access(tensordict: TensorDictBase, device: torch.device) -> bool:
    """Whether a per-step module may read and write ``tensordict`` through :func:`read_entry` and
    :func:`write_entry` with ``direct=True``: a plain ``TensorDict`` on ``device`` (or without one).

    The public ``get``/``set`` parse the key and check each value's shape and device, about 2
    and 5 us a call: as much as the arithmetic of a small network's step. A module whose
    outputs are built from the tensordict's own entries (so shaped like its batch) skips those
    checks; a lazy stack, a tensordict on another device, or any other subclass keeps them.
    """
    if type(tensordict) is not TensorDict:
        return False
    own = tensordict.device
    return own is None or own == device


def read_entry(tensordict: TensorDictBase, key: tuple[str, ...], direct: bool):
    """``tensordict.get(key, None)`` for a :func:`key_tuple`, without the key parsing when ``direct``."""
    return tensordict._get_tuple(key, None) if direct else tensordict.get(key, None)


def write_entry(tensordict: TensorDictBase, key: tuple[str, ...], value: torch.Tensor, direct: bool) -> None:
    """``tensordict.set(key, value)``; when ``direct`` (see :func:`direct_access`), without the
    shape and device checks, which the caller vouches for (``value`` is ``[*batch_size, ...]``).
    A locked tensordict still refuses the write."""
    if direct:
        tensordict._set_tuple(key, value, inplace=False, validated=True, non_blocking=False)
    else:
        tensordict.set(key, value)
