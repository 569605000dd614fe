"""The identity-labelled crop dataset's file format, shared by its writer (``tools.export.export_crops``,
``livemap trace export-crops``) and its readers (``models.reid.read_crops_csv``, the VAE's training data).

``<root>/crops.csv`` has one row per crop: ``file`` (the PNG, relative to ``<root>``), ``object_id`` (the
trace's identity), ``cls``, ``vehicle_id`` and ``frame_index`` of the frame it was cut from, ``t_s``, the
object's visible box ``u0, v0, u1, v1`` in pixels (the trace's, inclusive), ``visible_fraction`` and
``distance_m`` from the camera to the object's centre. Torch-free, so the exporter needs no training extra.
"""

CROPS_CSV = "crops.csv"
CROPS_CSV_COLUMNS = ("file", "object_id", "cls", "vehicle_id", "frame_index", "t_s", "u0", "v0", "u1", "v1",
                     "visible_fraction", "distance_m")
