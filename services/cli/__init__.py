"""The umbrella ``arcoord`` command."""
