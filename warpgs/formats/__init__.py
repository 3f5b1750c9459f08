"""File formats: bounded .npz (restricted unpickler), .ply, .png readers and writers, training
checkpoints that refuse to be resumed wrongly, and a run's metrics log."""
