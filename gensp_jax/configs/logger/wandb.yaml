# Weights & Biases beside metrics.jsonl (pip install -e ".[wandb]"); the run id is kept in the run
# directory, so a resumed run continues the same W&B run.
wandb:
  project: gensp_jax
  entity: null     # null: your default entity
  group: null      # e.g. a sweep's name
  tags: []
  mode: online     # online | offline (sync later with `wandb sync`) | disabled
  dir: null        # null: RUN_DIR (W&B writes RUN_DIR/wandb/)
