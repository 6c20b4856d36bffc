"""The final manifest (``WORKDIR/dataset``): the one contract between the pipeline, the
simulator's synthetic sets, the release import and training.

- ``dataset.schema``  the trajectory and frame tables, images per motion, image size
- ``dataset.sample``  a camera path → the training sample (relative poses, scale, local
                      motions, the static check) and its frame table
- ``dataset.images``  the content-addressed JPEG (and depth) store, and the one image
                      route from a picture to what a model sees
- ``dataset.export``  ``DatasetWriter`` (the Parquet export is the first) and the atomic
                      publish of ``WORKDIR/dataset``
- ``dataset.reader``  ``Manifest``: reads an export and refuses what it cannot read

It may import ``poses`` and ``manifests``; stages, the simulator, training and the app
import it (docs/ARCHITECTURE.md).
"""
