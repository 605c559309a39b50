"""Datasets: the paper's joint grid with noise, written atomically and loaded with its split."""

from ikml.data.dataset import IKDataset, data_spec, ensure_dataset, load_dataset, prepare_dataset

__all__ = ["IKDataset", "data_spec", "ensure_dataset", "load_dataset", "prepare_dataset"]
