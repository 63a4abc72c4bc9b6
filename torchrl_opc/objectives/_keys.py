"""The ``in_keys`` / ``out_keys`` of the package's losses, as TorchRL's losses expose them."""

from __future__ import annotations

from tensordict.nn.common import NestedKey


class LossKeysMixin:
    """``in_keys`` that follow ``set_keys``, ``out_keys`` that ``select_out_keys`` narrows.

    A loss lists its input entries in :meth:`_input_keys` (from its
    ``tensor_keys``) and its output entries in ``DEFAULT_OUT_KEYS``; the mixin
    comes before ``LossModule`` in the bases. Like TorchRL's ``SACLoss``, the
    lists are built on first use and rebuilt when ``set_keys`` resets
    ``_in_keys``.
    """

    DEFAULT_OUT_KEYS: tuple[str, ...] = ()
    _in_keys: list[NestedKey] | None = None
    _out_keys: list[NestedKey] | None = None

    def _set_in_keys(self) -> None:
        self._in_keys = self._input_keys()  # each loss defines _input_keys

    @property
    def in_keys(self) -> list[NestedKey]:
        """The input entries ``forward`` reads (follows :meth:`set_keys`)."""
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[NestedKey]:
        """The entries of ``forward``'s output (narrowed by ``select_out_keys``)."""
        if self._out_keys is None:
            self._out_keys = list(self.DEFAULT_OUT_KEYS)
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values: list[NestedKey]) -> None:
        self._out_keys = values
