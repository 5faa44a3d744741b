"""Novel view synthesis from the store: data, warping, models, losses, metrics, training and evaluation."""
