"""Training and evaluation loops: the layer that puts data and models together.

Imports data (datasets, modality encoders) and models (experts, losses); neither imports it.
"""
