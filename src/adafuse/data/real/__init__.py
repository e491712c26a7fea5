"""Real datasets: converters into the project's dataset format and a dataset checker.

* `inoutdoor`: InOutDoor RGB-D People (Mees et al. 2016), OpenCV-YAML annotations.
* `rgbd_people`: RGB-D People, Unihall (Spinello & Arras 2011), Kinect disparity PGMs and track
  annotation files.
* `own_data`: a user's own recordings with COCO boxes (docs/datasets.md).
* `check`: validates any of these folders, or a converted one, and summarises it.

Shared pieces: `opencv_yaml` (OpenCV ``cv::FileStorage`` YAML), `geometry` (box scaling,
clipping, 90-degree rotation), `problems` (one-line bad-input errors, ``--skip-bad``, checked
image readers), `writer` (the project format on disk, staged and renamed).
"""
