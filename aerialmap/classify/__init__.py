"""Cell classifiers (torch MLP with context retraining), labels and evaluation metrics."""
