"""Datasets: the InOutDoor-Sim generator, dataset loading and modality encoders."""
