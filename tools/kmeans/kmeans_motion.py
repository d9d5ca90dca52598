"""`python tools/kmeans/kmeans_motion.py [--infos data/infos/train.pkl] [--out data/kmeans] [--k K]`:
the motion anchors: 6 per class (SparseDrive's kmeans_motion.py)."""
from _kmeans import main

if __name__ == "__main__":
    main("motion")
