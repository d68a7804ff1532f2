"""Image -> face crop -> landmark model -> 146 subset -> blendshape model -> 52 scores + head rotation.

Each model is a :class:`Stage`: a registered name (torch, shipped weights) or
an exported file (``.onnx`` / ``.tflite``) run in-process on one of the
harness backends, so the two stages may use different variants. The crop is a
square resampled to 256x256: the image's centred square by default, or one
made from a face box (``box``: x0, y0, x1, y1 in image pixels), squared and
widened by ``margin`` (renders in training have the face box at about half
the crop). On a still image the landmarks of that box crop then define a
tracked crop (``TrackedCrop``: eyes level, face centred and scaled, as
MediaPipe's tracker crops) and a second landmark pass on it gives the result.
Landmarks go back to image pixels through the crop's similarity (z scales with
it); the blendshape model reads the 146 points in an upright frame (image
pixels shifted and scaled as the crop is, not rotated), so its rotation is the
camera's.

With a detector (``detector``: ``Pipeline.faces``) and no box, the faces are found first
(``models.detector.detect``) and each detected box makes its first crop.

One module per job: ``image`` (decoding, fuzz hardening), ``crop`` (crop and
warp geometry), ``stage`` (a model on a backend), ``detect`` (the detector stage), ``face`` (the pipeline),
``overlay`` (drawing), ``timing`` (per-frame app-side cost), ``definition`` (which definition adapter maps another
landmark model's points into ours before our blendshape model).
"""
from harness.pipeline.crop import (CROP, Crop, TrackedCrop, crop_for, crop_input, parse_box, upright_points,
                                   warp_to_crop)
from harness.pipeline.face import Pipeline, Result, task_io
from harness.pipeline.image import IMAGE_FORMATS, MAX_PIXELS, check_image, load_image, to_rgb8
from harness.pipeline.overlay import overlay, overlay_faces, save_png
from harness.pipeline.stage import FILE_BACKENDS, Stage
from harness.pipeline.timing import measure_pre_post_ms

__all__ = ["CROP", "Crop", "TrackedCrop", "crop_for", "crop_input", "parse_box", "upright_points", "warp_to_crop",
           "Pipeline", "Result", "task_io", "IMAGE_FORMATS", "MAX_PIXELS", "check_image", "load_image", "to_rgb8",
           "overlay", "overlay_faces", "save_png", "FILE_BACKENDS", "Stage", "measure_pre_post_ms"]
