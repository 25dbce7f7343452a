"""Training: supervised pretraining (Mayer et al.) and Algorithm 1 of Zoom and Learn."""
