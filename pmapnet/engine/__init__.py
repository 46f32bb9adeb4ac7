"""How runs are trained: the loop (:mod:`.fit`), validation (:mod:`.validate`), the metrics history
(:mod:`.history`) and distributed training (:mod:`.distributed`). Inference (:mod:`pmapnet.evaluate`,
:mod:`pmapnet.predict`) uses :mod:`.validate`'s evaluation epoch, never :mod:`.fit`."""
