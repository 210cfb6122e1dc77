"""The inference side: a trained or built-in policy as evaluation, deployment and the dashboard fly it.

- :mod:`.base`: the batched :class:`~.base.Policy` protocol, :class:`~.base.PolicyError` and the registry of
  built-in policies and folder kinds;
- :mod:`.manifest`: a policy folder's ``manifest.json`` (write, read with sha256 checks, camera checks);
- :mod:`.actor`: :class:`~.actor.Actor` (normaliser + MLP) and :class:`~.actor.ActorPolicy` (frozen encoder +
  actor);
- :mod:`.onnx`: the controller as one graph (:class:`~.onnx.ControllerGraph`) and its onnxruntime runner
  (:class:`~.onnx.OnnxPolicy`);
- :mod:`.loading`: :func:`~.loading.load_policy`, a name or folder -> policy.

Nothing here imports the training code; ``train/export.py`` writes the folders this package reads.
"""
