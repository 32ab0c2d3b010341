"""Readers (and a few writers) of benchmark ground truth in each source's native format.

One module per format; every function returns numpy arrays in the library's conventions
(OpenCV camera axes, ``cam2world`` 4x4 float64, metres, z-depth with 0 = invalid) and raises
:class:`~dynamicverse.errors.FormatError` naming the file when a file is malformed:

* :mod:`~dynamicverse.io.formats.sintel`: ``.dpt`` depth, ``.cam`` cameras, ``.flo`` flow.
* :mod:`~dynamicverse.io.formats.kitti`: depth PNGs (``/256``) and odometry pose files.
* :mod:`~dynamicverse.io.formats.tum`: TUM RGB-D lists, trajectories, depth PNGs (``/5000``), association.
* :mod:`~dynamicverse.io.formats.bonn`: Bonn RGB-D Dynamic (TUM layout).
* :mod:`~dynamicverse.io.formats.tartanair`: NED ``pose_left.txt`` and ``.npy`` depth.
* :mod:`~dynamicverse.io.formats.sevenscenes`: 7-Scenes frames (millimetre depth, 4x4 poses).
* :mod:`~dynamicverse.io.formats.inputs`: depth videos, trajectories and intrinsics from whichever
  file, folder or dataset a user names (the CLI's inputs), each file's reader looked up by suffix.

Importing this package is cheap; OpenCV loads when a PNG is first read.
"""
