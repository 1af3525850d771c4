"""What the driver and the engineer see: the bird's-eye top view and the live view in a browser.

``topview``: the four cameras' left eyes warped onto the floor around the car
(one ``cv2.remap`` table per camera), blended at the seams, with the car, the
cones, the predicted path and the watchdog's stop zone drawn on top.
``live``: an HTTP server inside the process (view only) with an MJPEG stream
of the top view, the cameras and a status feed. ``nodes``: both as nodes of
a run (``[view]``, joined through ``avapp.addons``). ``calibrate``: the
ground homography of a camera from four floor points of one of its images.
"""
