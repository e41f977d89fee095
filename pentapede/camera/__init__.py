"""The hand camera, drawn two ways: MuJoCo's OpenGL renderer on the host, and a ray camera in JAX.

One job a module; nothing is imported here, so ``pentapede/__init__.py`` can load
``gl_backend`` before anything imports ``mujoco``.

  settings              the model copy and render flags both renderers share, the camera names
  gl_backend            MUJOCO_GL: EGL or OSMesa, chosen before ``mujoco`` is imported
  gl_frames             one GL context drawing frames as tiles of one buffer; a render worker
  gl_renderer           ``CameraRenderer`` (and its hand / tracking views) over a worker pool
  video                 mp4s: the tracking view with the hand camera's inset and text
  ray_inputs            what a ray-camera frame is drawn from: ``Poses`` and ``Looks``
  ray_primitives        ray tests, normals and bounding boxes of planes, spheres, capsules,
                        ellipsoids and boxes
  ray_textures          2D textures: mip levels, sRGB, trilinear sampling
  ray_scene             the geoms, lights, pixel rays and screen tiles read from an ``MjModel``
  ray_trace             the nearest hit of each pixel, over every geom or culled per tile
  ray_shading           colour as MuJoCo's classic renderer lights it, and the sensor
  ray_camera            ``RayCamera``: the batched API on top (segment, depth, render)
  ray_renderer          ``RayRenderer``: the ray camera behind the GL renderer's interface
  randomization_ranges  the image randomization's ranges and named sets (plain data)
  randomization         ``ImageRandomizer``: per-env looks drawn in JAX within those ranges
  crosscheck            the ray camera against MuJoCo's renderer on posed random states
"""
