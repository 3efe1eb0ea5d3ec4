"""``set_keys`` for the library's TensorDict modules, after TorchRL's ``LossModule`` convention."""
from __future__ import annotations

from tensordict.utils import NestedKey, unravel_key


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
