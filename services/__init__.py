"""arcoord: edge-cloud coordination platform for multi-user augmented reality.

Each sub-package under ``services/`` is one service (one folder, one image, one
entry point); ``common`` holds what they share and ``cli`` the umbrella command.
"""
