"""The Studio: the Viser web app over the training loop."""
