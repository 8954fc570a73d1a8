name: wandb
project: affordvla
# offline unless a wandb login is configured and offline=false
offline: true
