"""DAgger rounds (Ross et al. 2011, as rsl_rl's ``Distillation``): the student drives.

A batched ``VecEnv`` with the hand camera drawn every step; with probability ``beta`` per
env and step the teacher's action is executed instead; the teacher labels every visited
state (its action; the ball's truth and its pixels in the frame,
``ball_labels.BallPictures``); the samples are written as a shard of the round, join the
training samples and training goes on. A later chunk of rounds (``--init-from``)
aggregates the earlier rounds' shards again (``common.prior_dagger_rounds``).

One round loop (``common.run_rounds``) and two backends of its ``common.Backend``, which
share only ``common``:
  host    ``host.HostBackend``: MuJoCo's OpenGL renderer, the samples in host memory
  device  ``device.DeviceBackend``: the JAX ray camera, a device ring buffer
          (``ring_buffer``), the rollout and the gradient steps in jitted loops
``student.train.distill`` chooses one (``DaggerConfig.backend``). The submodules are
imported by name; this package loads none of them.
"""
