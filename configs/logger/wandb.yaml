name: wandb
# logger.offline: null (the default) logs online when you are logged in (WANDB_API_KEY or `wandb login`),
# else offline (runs land in <run_dir>/wandb; `wandb sync` them later); true / false force offline / online.
