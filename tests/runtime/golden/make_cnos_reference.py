"""Writes cnos_reference.json: what the CNOS reference code itself computes on the input of
tests/helpers/cnos_reference_inputs.py.

Run with the reference checkout (nv-nguyen/cnos @bfa5a25) on the path, in a scratch venv that has its
dependencies (pytorch_lightning, ruamel.yaml), never in the project:

    git -C CNOS_MIRROR archive bfa5a25 src segment_anything | tar -x -C /tmp/cnos_ref
    PYTHONPATH=/tmp/cnos_ref:tests /tmp/cnosref-venv/bin/python \
        tests/runtime/golden/make_cnos_reference.py

It runs the reference's own steps of `CNOS.test_step` on that input: the image round trip
(`inv_rgb_transform` of the normalised image, uint8), SAM-style boxes (segment_anything's
`batched_mask_to_box`, last pixel inclusive), `Detections.remove_very_small_detections`,
`CustomDINOv2.process_rgb_proposals` + `forward_by_chunk`, templates through `BOPTemplate`'s steps
(PIL `getbbox`, `CropResizePad`, `Normalize`), `CNOS.find_matched_proposals` with `PairwiseSimilarity`
and `avg_5`, and `Detections.apply_nms_per_object_id`, with the configs/model/cnos.yaml values.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torchvision.transforms as T
from helpers.cnos_reference_inputs import OBJ_IDS, PooledProjection, scene, templates
from PIL import Image
from segment_anything.utils.amg import batched_mask_to_box
from src.model.detector import CNOS
from src.model.dinov2 import CustomDINOv2
from src.model.loss import PairwiseSimilarity
from src.model.utils import Detections
from src.utils.bbox_utils import CropResizePad

MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


def reference_templates(network):
    rgbs, masks = templates()
    processor, normalize = CropResizePad(224), T.Compose([T.Normalize(mean=MEAN, std=STD)])
    descriptors = []
    for obj_rgbs, obj_masks in zip(rgbs, masks, strict=True):
        images, boxes = [], []
        for rgb, mask in zip(obj_rgbs, obj_masks, strict=True):
            rgba = Image.fromarray(np.dstack([rgb, mask.astype(np.uint8) * 255]), "RGBA")
            boxes.append(rgba.getbbox())
            images.append(torch.from_numpy(np.array(rgba.convert("RGB")) / 255).float())
        crops = normalize(processor(torch.stack(images).permute(0, 3, 1, 2), torch.tensor(np.array(boxes))))
        descriptors.append(network(crops))
    return torch.stack(descriptors)


def main() -> None:
    network = PooledProjection()
    image, masks = scene()
    normalised = T.Compose([T.ToTensor(), T.Normalize(mean=MEAN, std=STD)])(Image.fromarray(image))
    inverse = T.Normalize(mean=[-m / s for m, s in zip(MEAN, STD, strict=True)], std=[1 / s for s in STD])
    image_np = np.uint8(inverse(normalised).cpu().numpy().transpose(1, 2, 0).clip(0, 1) * 255)

    masks = torch.from_numpy(masks)
    detections = Detections({"masks": masks, "boxes": batched_mask_to_box(masks),
                             "proposal_index": torch.arange(len(masks))})
    detections.remove_very_small_detections(SimpleNamespace(min_box_size=0.05, min_mask_size=3e-4))
    descriptor = CustomDINOv2("pooled_projection", network, "x_norm_clstoken", 224, 16, 640)
    query = descriptor(image_np, detections)

    cnos = SimpleNamespace(
        matching_config=SimpleNamespace(metric=PairwiseSimilarity(), aggregation_function="avg_5",
                                        confidence_thresh=0.15, max_num_instances=100),
        ref_data={"descriptors": reference_templates(network)},
    )
    selected, obj_index, scores, _ = CNOS.find_matched_proposals(cnos, query)
    kept_by_filter = detections.proposal_index.tolist()
    detections.filter(selected)
    detections.add_attribute("scores", scores)
    detections.add_attribute("object_ids", obj_index)
    detections.apply_nms_per_object_id(nms_thresh=0.25)
    xywh = torch.cat([detections.boxes[:, :2], detections.boxes[:, 2:] - detections.boxes[:, :2]], 1)
    golden = {
        "computed_by": "tests/runtime/golden/make_cnos_reference.py with nv-nguyen/cnos @bfa5a25",
        "round_trip_changed_pixels": int((image_np != image).sum()),
        "kept_by_filter": kept_by_filter,
        "detections": [
            {"proposal": int(p), "obj_index": int(o), "reference_category_id": int(o) + 1,
             "obj_id": OBJ_IDS[int(o)], "score": float(s), "reference_bbox_xywh": [int(v) for v in box]}
            for p, o, s, box in zip(detections.proposal_index, detections.object_ids, detections.scores,
                                    xywh, strict=True)
        ],
    }
    path = Path(__file__).with_name("cnos_reference.json")
    path.write_text(json.dumps(golden) + "\n")
    print(f"{path}: {len(golden['detections'])} detections, filter kept {len(kept_by_filter)}")


if __name__ == "__main__":
    main()
