"""The ORB-SLAM3 engine: DBoW2 vocabulary training, settings files and an offline runner.

``vocabulary`` and ``settings`` need only numpy/OpenCV; ``offline`` imports the GPL-3
``pyorbslam3`` bindings when it runs, so only the ORB-SLAM3 image has to install them.
"""
