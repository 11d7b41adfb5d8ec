"""Type stubs of the native module ``pmrs._core`` (crate ``pm-py``)."""

import torch

__version__: str

def composite(
    sigma: torch.Tensor,
    deltas: torch.Tensor,
    values: torch.Tensor,
    *,
    t: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(values [R,C], weights [R,N], transmittance [R,N], opacity [R], depth [R])."""

def positional_encoding(x: torch.Tensor, n_freqs: int, include_input: bool = True) -> torch.Tensor: ...
def _bridge_identity(x: torch.Tensor) -> torch.Tensor: ...
def _panic_for_test() -> None: ...
