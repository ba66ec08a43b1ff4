"""Training engine: one trainer for both heads (``trainer``), atomic resumable checkpoints
(``checkpoint``), DDP under torchrun (``distributed``) and the typed training config (``config``)."""
