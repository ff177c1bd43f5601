"""Training DALF (issue #12): synthetic pairs, detector sampling and the loss terms.

Submodules are imported explicitly (``from dalf_model.train.pairs import ...``), so that
importing one piece of the training code does not pull in the others.
"""
