"""The 6D pose stage: each detection's model-to-camera pose from its best templates (`coarse`), refined on
depth by ICP or, without depth, on its silhouette (`refine`), with the posed model rendered on the CPU
(`render`); `stage` runs it on a Segmenter's Detections and `masks` lets the posed model fix their masks."""
