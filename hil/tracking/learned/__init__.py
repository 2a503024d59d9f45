"""The learned, amplitude-aware detector: simulated dataset, network, training, inference.

- `dataset`: frames rendered by the forward model, with class and centre labels, as .npz shards;
- `model`: a small CenterNet-style network for CPU inference at 10 Hz;
- `train`: reproducible training (CPU, CUDA, or DDP under torchrun);
- `detector`: `LearnedDetector`, the `Detector` the tracking layer runs.
"""
