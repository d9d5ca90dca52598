"""`python tools/kmeans/kmeans_det.py [--infos data/infos/train.pkl] [--out data/kmeans] [--k K]`:
the detection anchors: 900 boxes (SparseDrive's kmeans_det.py)."""
from _kmeans import main

if __name__ == "__main__":
    main("det")
