"""Training the detector: the loss (:mod:`.loss`), the training loop and its command
(``python -m perception.training.train``), torch DDP (:mod:`.distributed`) and shipping a checkpoint
(``python -m perception.training.pack``)."""
