"""Training of the learned controllers of torchelbow (issue 5).

* ``python -m train.reflex --out DIR``: neural reflexes standing in for the equation spasticity
  models (imitation, then fine-tuning through the differentiable plant), evaluated on held-out
  velocities and gains (``DIR/metrics.json``, a figure, checkpoints).
* ``python -m train.voluntary --out DIR``: a voluntary (supraspinal) elbow controller trained by
  backpropagation through plant rollouts, usable as the drive ``C`` of the stretch experiment.
"""
