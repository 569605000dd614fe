"""Model definitions (torch), training, pruning, export, and the shipped ONNX files with their model card.

Not built yet: it lands with the models issue. Training data comes from ``livemap trace export-yolo`` and
``livemap trace export-crops``.
"""
