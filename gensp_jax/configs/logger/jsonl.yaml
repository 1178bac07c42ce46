# RUN_DIR/metrics.jsonl, one row of flat keys per chunk (always written: plots and resume read it).
# Several loggers at once: logger=[tensorboard,wandb].
jsonl: {}
