"""Dataset formats arcoord reads and writes: EuRoC ASL folders and TUM trajectory files."""
