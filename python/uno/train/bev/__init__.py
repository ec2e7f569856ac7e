"""uno.train.bev: BEV semantic occupancy training (``uno finetune``): batches (``batch``), early stopping
(``early_stopping``) and the run itself (``loop``); its configuration is ``uno.loading.finetune_config``
and its labelled windows ``uno.data.labelled``."""

from uno.train.bev.loop import build_finetune, finetune_overrides, run_finetune

__all__ = ["build_finetune", "finetune_overrides", "run_finetune"]
