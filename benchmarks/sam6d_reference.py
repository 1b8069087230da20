"""SAM-6D's own scoring code on the input of tests/runtime/sam6d_reference_inputs.py: writes the golden values of
tests/runtime/test_sam6d_reference.py (golden/sam6d_reference.json).

Run in a scratch environment with torch, torchvision, scipy and trimesh, never in the project's venv, with a
SAM-6D checkout (JiehongLin/SAM-6D @1c2543b) whose `SAM-6D/Instance_Segmentation_Model` folder is ISM:

    PY benchmarks/sam6d_reference.py --ism ISM [--out tests/runtime/golden/sam6d_reference.json]

What SAM-6D's `Instance_Segmentation_Model.test_step` does after the proposals and the network, with its
configs/model/ISM_sam.yaml values, each step its own code called as it is:

- patch descriptors: `CustomDINOv2.compute_cls_and_patch_features` (AvgPool2d validity `> validpatch_thresh`,
  invalid patches zeroed, F.normalize), its network replaced by the given tokens, for the proposals' and the
  templates' crop masks;
- `compute_semantic_score` (`PairwiseSimilarity`, `avg_5`, `confidence_thresh` 0.2, `best_template_pose`);
- `compute_appearance_score`, `project_template_to_image` (with `Calculate_the_query_translation`; points
  and depth in its metres) and `compute_geometric_score` (`visible_thred` 0.5), the final score;
- `Detections.apply_nms_per_object_id` (`nms_thresh` 0.25) on SAM's last-pixel-inclusive boxes.

`compute_geometric_score` is called one proposal at a time: its `compute_iou` zeroes every proposal's IoU
when one pair does not overlap (a bug the project keeps fixed), and on its own a proposal gets its own IoU.
The modules that only the training, the data loading or the network need (pytorch_lightning, hydra,
ruamel.yaml where absent) are replaced by empty modules here, in this process only.
"""

from __future__ import annotations

import argparse
import json
import sys
import types
from pathlib import Path
from types import SimpleNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "runtime"))


def stub_modules() -> None:
    for name in ("pytorch_lightning", "hydra", "hydra.utils"):
        module = types.ModuleType(name)
        module.LightningModule = object
        module.instantiate = None
        sys.modules[name] = module
    try:
        import ruamel.yaml  # noqa: F401
    except ModuleNotFoundError:
        for name in ("ruamel", "ruamel.yaml", "ruamel_yaml"):
            sys.modules[name] = types.ModuleType(name)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ism", type=Path, required=True, help="SAM-6D's Instance_Segmentation_Model folder")
    parser.add_argument("--commit", default="1c2543b", help="the checkout's commit, for the record")
    parser.add_argument("--out", type=Path, default=REPO / "tests" / "runtime" / "golden" / "sam6d_reference.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(args.ism.resolve()))
    stub_modules()

    import torch
    from model.detector import Instance_Segmentation_Model as ISM
    from model.dinov2 import CustomDINOv2
    from model.loss import PairwiseSimilarity
    from model.utils import Detections
    from sam6d_reference_inputs import NMS_IOU, OBJECTS, PATCH, SEMANTIC_THRESHOLD, VIEWS, VISIBLE_THRESHOLD, scene

    inputs = scene()

    def patch_descriptors(tokens, crop_masks):
        network = SimpleNamespace(model=lambda images, is_training: {"x_norm_patchtokens": tokens,
                                                                      "x_norm_clstoken": None},
                                  patch_kernel=torch.nn.AvgPool2d(kernel_size=PATCH, stride=PATCH),
                                  validpatch_thresh=0.5)
        return CustomDINOv2.compute_cls_and_patch_features(network, None, crop_masks)[1]

    class Model:  # the ISM methods that scoring runs, on SAM-6D's ref_data
        compute_semantic_score = ISM.compute_semantic_score
        best_template_pose = ISM.best_template_pose
        compute_appearance_score = ISM.compute_appearance_score
        project_template_to_image = ISM.project_template_to_image
        Calculate_the_query_translation = ISM.Calculate_the_query_translation
        compute_geometric_score = ISM.compute_geometric_score

    model = Model()
    model.matching_config = SimpleNamespace(metric=PairwiseSimilarity(), aggregation_function="avg_5",
                                            confidence_thresh=SEMANTIC_THRESHOLD)
    template_patches = patch_descriptors(inputs["template_tokens"].flatten(0, 1),
                                         inputs["template_masks"].flatten(0, 1))
    poses = torch.eye(4).repeat(VIEWS, 1, 1)
    poses[:, :3, :3] = inputs["rotations"]
    model.ref_data = {"descriptors": inputs["template_cls"],
                      "appe_descriptors": template_patches.reshape(OBJECTS, VIEWS, *template_patches.shape[1:]),
                      "poses": poses, "pointcloud": inputs["points"] / 1000.0}
    query_patches = patch_descriptors(inputs["tokens"], inputs["crop_masks"])

    selected, obj_index, semantic, best_template = model.compute_semantic_score(inputs["cls"])
    query_patches = query_patches[selected]
    appearance, ref_patches = model.compute_appearance_score(best_template, obj_index, query_patches)
    batch = {"depth": inputs["depth"][None], "cam_intrinsic": inputs["K"][None], "depth_scale": 1.0}
    masks = inputs["masks"][selected].float()
    image_uv = model.project_template_to_image(best_template, obj_index, batch, masks.clone())
    boxes = inputs["boxes"][selected] - torch.tensor([0, 0, 1, 1])  # SAM's boxes: last pixel inclusive
    geometric, visible = [], []
    for i in range(len(selected)):
        iou, ratio = model.compute_geometric_score(image_uv[i:i + 1], SimpleNamespace(boxes=boxes[i:i + 1]),
                                                   query_patches[i:i + 1], ref_patches[i:i + 1],
                                                   visible_thred=VISIBLE_THRESHOLD)
        geometric.append(float(iou) if not torch.is_tensor(iou) else float(iou[0]))
        visible.append(float(ratio[0]))
    geometric, visible = torch.tensor(geometric), torch.tensor(visible)
    final = (semantic + appearance + geometric * visible) / (1 + 1 + visible)
    detections = Detections({"masks": masks, "boxes": boxes})
    detections.add_attribute("scores", final)
    detections.add_attribute("object_ids", obj_index)
    detections.add_attribute("index", selected)
    detections.apply_nms_per_object_id(nms_thresh=NMS_IOU)
    golden = {"computed_by": f"benchmarks/sam6d_reference.py with JiehongLin/SAM-6D @{args.commit}",
              "selected": selected.tolist(), "obj_index": obj_index.tolist(),
              "best_template": best_template.tolist(), "semantic": semantic.tolist(),
              "appearance": appearance.tolist(), "visible": visible.tolist(), "geometric": geometric.tolist(),
              "final": final.tolist(), "image_uv_boxes": torch.cat([image_uv.amin(dim=1), image_uv.amax(dim=1)],
                                                                    dim=1).tolist(),
              "kept_after_nms": detections.index.tolist(),
              "valid_query_patches": int((query_patches.abs().sum(-1) > 0).sum()),
              "valid_template_patches": int((template_patches.abs().sum(-1) > 0).sum())}
    args.out.write_text(json.dumps(golden, indent=1) + "\n")
    print(json.dumps(golden, indent=1))


if __name__ == "__main__":
    main()
