"""siglona: SigLoMa quadruped loco-manipulation as a modular TorchRL stack."""

__version__ = "0.1.0"
