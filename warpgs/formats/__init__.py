"""File formats: bounded .npz (restricted unpickler), .ply, .png readers and writers, and training
checkpoints that refuse to be resumed wrongly."""
