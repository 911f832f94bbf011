"""`karnet eval-classifier` (being written)."""


def eval_classifier() -> None:
    """Evaluate a trained classifier on a dataset split."""
    raise NotImplementedError
