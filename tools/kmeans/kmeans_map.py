"""`python tools/kmeans/kmeans_map.py [--infos data/infos/train.pkl] [--out data/kmeans] [--k K]`:
the map anchors: 100 polylines (SparseDrive's kmeans_map.py)."""
from _kmeans import main

if __name__ == "__main__":
    main("map")
