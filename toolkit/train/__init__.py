"""Training (torch): the public base (``pretrain``), the per-room private network (``retrain``),
their losses, and the sensor filter's learned face mask."""
