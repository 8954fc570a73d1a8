"""affordvla: Afford-VLA (action-aligned visual planning via internalized affordance) on PyTorch Lightning."""

__version__ = "0.1.0"
