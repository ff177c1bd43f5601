"""Training DALF: synthetic pairs (``pairs``), keypoint sampling (``sampler``), the loss
terms (``losses``), the forward pass of a batch (``objective``), the loop with its stages,
checkpoints and resumption (``trainer``, ``checkpoint``) and the validation figure
(``validation``).

Submodules are imported explicitly (``from dalf_model.train.trainer import Trainer``), so that
importing one piece of the training code does not pull in the others.
"""
