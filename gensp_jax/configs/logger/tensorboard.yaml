# TensorBoard event files (tensorboardX) beside metrics.jsonl: `tensorboard --logdir RUN_DIR/tensorboard`.
tensorboard:
  dir: null        # null: RUN_DIR/tensorboard
