"""The paper's ablation tables as commands: train, evaluate and tabulate one table
(:mod:`.ablate`), and a wandb sweep file's grid run offline (:mod:`.sweep`)."""
