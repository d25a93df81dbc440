#!/usr/bin/env python3
"""Tiny, hand-built ONNX models for drivemeta's model-runner tests (fixtures/models/).

Every model is built around one shared "palette" classifier: a 1x1 Conv that gives each pixel
the nearest of seven colour centroids, so tests can paint an image in known colours and know
exactly what the model must answer, with no trained weights to ship. The seven classes:

    index  name           RGB centroid
    0      road           (128, 128, 128)
    1      vegetation     (  0, 160,   0)
    2      sky            (100, 150, 255)
    3      car            (255,   0,   0)
    4      person         (255, 255,   0)
    5      traffic_cone   (255, 128,   0)
    6      building       ( 90,  60,  40)

On x = pixel / 255 (NCHW, float) the Conv has weight[c] = 2 * w_c and bias[c] = -|w_c|^2 with
w_c = centroid_c / 255, so logit_c = |x|^2 - |x - w_c|^2 and argmax over the channel axis is the
nearest centroid.

Files written (opset 13, IR version 8, so older runtimes load them):

    palette_logits_nchw.onnx       image f32 [1,3,32,32] (0..1)     -> logits f32 [1,7,32,32]
    palette_logits_half_nchw.onnx  image f32 [1,3,32,32]            -> logits f32 [1,7,16,16]
                                   (conv, then AveragePool 2x2 stride 2)
    palette_labels_nhwc.onnx       pixels u8 [1,32,32,3] (0..255)   -> labels i64 [1,32,32]
                                   (Cast, Mul 1/255, Transpose to NCHW, conv, ArgMax axis 1)
    palette_labels_any_size.onnx   the same with dynamic height and width [1,H,W,3] -> [1,H,W]
                                   (the demo's model, fixtures/demo)
    palette_boxes.onnx             image_tensor u8 [1,height,width,3] -> TF-SSD-style constant
                                   detection_boxes f32 [1,3,4] (ymin,xmin,ymax,xmax, 0..1),
                                   detection_scores f32 [1,3], detection_classes f32 [1,3],
                                   num_detections f32 [1]; every output is multiplied by
                                   1 + 0 * ReduceMean(Cast(image_tensor)) so that no optimizer
                                   drops the input
    palette_masks.onnx             image f32 [1,3,32,32]            -> masks f32 [2,1,32,32]
                                   (1.0 where argmax == car, resp. traffic_cone),
                                   mask_classes i64 [2] = [3, 5], mask_scores f32 [2] = [0.9, 0.7]
    palette_logits_half_batched.onnx  palette_logits_half_nchw.onnx with a dynamic batch axis:
                                   image f32 [N,3,32,32] -> logits f32 [N,7,16,16]
    palette_boxes_batched.onnx     the boxes model with a dynamic batch axis whose scores
                                   depend on each input: image_tensor u8 [N,h,w,3] ->
                                   detection_boxes [N,3,4] (the constant boxes),
                                   detection_scores [N,3] = constant score * mean(input n) / 255,
                                   detection_classes [N,3], num_detections [N]; so a bright
                                   frame keeps boxes a dark one does not, and a runner that
                                   reads another input's slice of a stacked call is caught
    bad_rank3.onnx                 image u8 [32,32,3] (no batch axis: the runner must refuse
                                   it) -> labels i64 [32,32] = ArgMax over the last axis

The output is deterministic (no randomness, no timestamps): running the script twice gives
byte-identical files.

    python3 scripts/gen_tiny_models.py            # writes fixtures/models/
    python3 scripts/gen_tiny_models.py --verify   # ... then checks each with onnxruntime
"""
import argparse
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

# (name, RGB centroid), indexed by class id.
PALETTE = (
    ("road", (128, 128, 128)),
    ("vegetation", (0, 160, 0)),
    ("sky", (100, 150, 255)),
    ("car", (255, 0, 0)),
    ("person", (255, 255, 0)),
    ("traffic_cone", (255, 128, 0)),
    ("building", (90, 60, 40)),
)
CLASS_NAMES = tuple(name for name, _ in PALETTE)
NUM_CLASSES = len(PALETTE)
ROAD, VEGETATION, SKY, CAR, PERSON, TRAFFIC_CONE, BUILDING = range(NUM_CLASSES)

OPSET = 13
IR_VERSION = 8
PRODUCER = "drivemeta gen_tiny_models.py"
SIZE = 32

# palette_boxes.onnx constants: (ymin, xmin, ymax, xmax), class, score.
BOXES = (
    ((0.0, 0.0, 0.5, 0.5), CAR, 0.9),
    ((0.25, 0.25, 0.75, 0.75), VEGETATION, 0.8),
    ((0.5, 0.5, 1.0, 1.0), CAR, 0.1),
)
# palette_masks.onnx constants: one mask per (class, score).
MASKS = ((CAR, 0.9), (TRAFFIC_CONE, 0.7))

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def palette_weights():
    """The 1x1 Conv's weight [7,3,1,1] and bias [7], float32."""
    w = np.array([rgb for _, rgb in PALETTE], dtype=np.float64) / 255.0
    weight = (2.0 * w).astype(np.float32).reshape(NUM_CLASSES, 3, 1, 1)
    bias = (-(w * w).sum(axis=1)).astype(np.float32)
    return weight, bias


def palette_conv(x, out, prefix="palette"):
    """Initializers and the Conv node taking NCHW x (0..1) to logits `out`."""
    weight, bias = palette_weights()
    inits = [numpy_helper.from_array(weight, f"{prefix}_weight"),
             numpy_helper.from_array(bias, f"{prefix}_bias")]
    node = helper.make_node("Conv", [x, f"{prefix}_weight", f"{prefix}_bias"], [out],
                            name=f"{prefix}_conv", kernel_shape=[1, 1])
    return inits, [node]


def const(name, array):
    """A Constant node producing `array` as `name`."""
    return helper.make_node("Constant", [], [name], name=f"{name}_const",
                            value=numpy_helper.from_array(np.asarray(array), name))


def make_model(name, doc, nodes, inputs, outputs, inits=()):
    graph = helper.make_graph(nodes, name, inputs, outputs, initializer=list(inits), doc_string=doc)
    model = helper.make_model(graph, producer_name=PRODUCER, producer_version="1",
                              opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    model.doc_string = doc
    onnx.checker.check_model(model, full_check=True)
    return model


def image_f32(name="image"):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, 3, SIZE, SIZE])


def logits_nchw():
    inits, nodes = palette_conv("image", "logits")
    return make_model(
        "palette_logits_nchw", "Palette classifier: logits of the nearest colour centroid.",
        nodes, [image_f32()],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, NUM_CLASSES, SIZE, SIZE])],
        inits)


def logits_half_nchw():
    inits, nodes = palette_conv("image", "full_logits")
    nodes.append(helper.make_node("AveragePool", ["full_logits"], ["logits"], name="half_pool",
                                  kernel_shape=[2, 2], strides=[2, 2]))
    half = SIZE // 2
    return make_model(
        "palette_logits_half_nchw", "Palette classifier at half resolution (2x2 average pool).",
        nodes, [image_f32()],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, NUM_CLASSES, half, half])],
        inits)


def labels_nhwc():
    nodes = [
        helper.make_node("Cast", ["pixels"], ["pixels_f"], name="to_float", to=TensorProto.FLOAT),
        const("inv255", np.array(1.0 / 255.0, dtype=np.float32)),
        helper.make_node("Mul", ["pixels_f", "inv255"], ["scaled"], name="scale"),
        helper.make_node("Transpose", ["scaled"], ["image"], name="to_nchw", perm=[0, 3, 1, 2]),
    ]
    inits, conv = palette_conv("image", "logits")
    nodes += conv
    nodes.append(helper.make_node("ArgMax", ["logits"], ["labels"], name="argmax", axis=1, keepdims=0))
    return make_model(
        "palette_labels_nhwc", "Palette classifier on raw uint8 NHWC pixels: per-pixel class ids.",
        nodes, [helper.make_tensor_value_info("pixels", TensorProto.UINT8, [1, SIZE, SIZE, 3])],
        [helper.make_tensor_value_info("labels", TensorProto.INT64, [1, SIZE, SIZE])],
        inits)


def labels_nhwc_any_size():
    """The labels model with dynamic height and width: the demo's model (fixtures/demo)."""
    model = labels_nhwc()
    graph = model.graph
    for value, dims in ((graph.input[0], [1, "height", "width", 3]), (graph.output[0], [1, "height", "width"])):
        for dim, size in zip(value.type.tensor_type.shape.dim, dims):
            if isinstance(size, str):
                dim.ClearField("dim_value")
                dim.dim_param = size
    graph.name = "palette_labels_any_size"
    onnx.checker.check_model(model, full_check=True)
    return model


def boxes():
    n = len(BOXES)
    nodes = [
        # one = 1 + 0 * mean(image): always 1.0, but keeps every output tied to the input.
        helper.make_node("Cast", ["image_tensor"], ["image_f"], name="to_float", to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["image_f"], ["image_mean"], name="mean", keepdims=0),
        const("zero", np.array(0.0, dtype=np.float32)),
        const("unit", np.array(1.0, dtype=np.float32)),
        helper.make_node("Mul", ["image_mean", "zero"], ["nothing"], name="times_zero"),
        helper.make_node("Add", ["nothing", "unit"], ["one"], name="plus_one"),
        const("boxes_const", np.array([[b for b, _, _ in BOXES]], dtype=np.float32)),
        const("scores_const", np.array([[s for _, _, s in BOXES]], dtype=np.float32)),
        const("classes_const", np.array([[c for _, c, _ in BOXES]], dtype=np.float32)),
        const("num_const", np.array([n], dtype=np.float32)),
    ]
    for out in ("detection_boxes", "detection_scores", "detection_classes", "num_detections"):
        src = {"detection_boxes": "boxes_const", "detection_scores": "scores_const",
               "detection_classes": "classes_const", "num_detections": "num_const"}[out]
        nodes.append(helper.make_node("Mul", [src, "one"], [out], name=f"{out}_mul"))
    return make_model(
        "palette_boxes", "Detector-shaped (TF SSD outputs) model returning three constant boxes.",
        nodes,
        [helper.make_tensor_value_info("image_tensor", TensorProto.UINT8, [1, "height", "width", 3])],
        [helper.make_tensor_value_info("detection_boxes", TensorProto.FLOAT, [1, n, 4]),
         helper.make_tensor_value_info("detection_scores", TensorProto.FLOAT, [1, n]),
         helper.make_tensor_value_info("detection_classes", TensorProto.FLOAT, [1, n]),
         helper.make_tensor_value_info("num_detections", TensorProto.FLOAT, [1])])


def masks():
    n = len(MASKS)
    inits, nodes = palette_conv("image", "logits")
    nodes += [
        helper.make_node("ArgMax", ["logits"], ["labels"], name="argmax", axis=1, keepdims=1),
        const("mask_class_ids", np.array([c for c, _ in MASKS], dtype=np.int64).reshape(n, 1, 1, 1)),
        helper.make_node("Equal", ["labels", "mask_class_ids"], ["is_class"], name="is_class"),
        helper.make_node("Cast", ["is_class"], ["masks"], name="to_mask", to=TensorProto.FLOAT),
        const("mask_classes", np.array([c for c, _ in MASKS], dtype=np.int64)),
        const("mask_scores", np.array([s for _, s in MASKS], dtype=np.float32)),
    ]
    return make_model(
        "palette_masks", "Instance-mask model: one mask for car pixels, one for traffic_cone pixels.",
        nodes, [image_f32()],
        [helper.make_tensor_value_info("masks", TensorProto.FLOAT, [n, 1, SIZE, SIZE]),
         helper.make_tensor_value_info("mask_classes", TensorProto.INT64, [n]),
         helper.make_tensor_value_info("mask_scores", TensorProto.FLOAT, [n])],
        inits)


def with_dynamic_batch(model, name):
    """`model` with the first axis of its input and outputs a dynamic `batch`."""
    graph = model.graph
    for value in list(graph.input) + list(graph.output):
        dim = value.type.tensor_type.shape.dim[0]
        dim.ClearField("dim_value")
        dim.dim_param = "batch"
    graph.name = name
    onnx.checker.check_model(model, full_check=True)
    return model


def logits_half_batched():
    return with_dynamic_batch(logits_half_nchw(), "palette_logits_half_batched")


def boxes_batched():
    n = len(BOXES)
    nodes = [
        helper.make_node("Cast", ["image_tensor"], ["image_f"], name="to_float", to=TensorProto.FLOAT),
        # brightness [N, 1] = mean of input n / 255; one [N, 1] = 1 per input.
        helper.make_node("ReduceMean", ["image_f"], ["image_mean"], name="mean", axes=[1, 2, 3], keepdims=1),
        const("per_input", np.array([-1, 1], dtype=np.int64)),
        helper.make_node("Reshape", ["image_mean", "per_input"], ["mean_n"], name="mean_per_input"),
        const("inv255", np.array(1.0 / 255.0, dtype=np.float32)),
        helper.make_node("Mul", ["mean_n", "inv255"], ["brightness"], name="brightness"),
        const("zero", np.array(0.0, dtype=np.float32)),
        const("unit", np.array(1.0, dtype=np.float32)),
        helper.make_node("Mul", ["brightness", "zero"], ["nothing"], name="times_zero"),
        helper.make_node("Add", ["nothing", "unit"], ["one"], name="plus_one"),
        const("per_input_box", np.array([-1, 1, 1], dtype=np.int64)),
        helper.make_node("Reshape", ["one", "per_input_box"], ["one_box"], name="one_per_box"),
        const("flat", np.array([-1], dtype=np.int64)),
        helper.make_node("Reshape", ["one", "flat"], ["one_flat"], name="one_per_count"),
        const("boxes_const", np.array([[b for b, _, _ in BOXES]], dtype=np.float32)),
        const("scores_const", np.array([[s for _, _, s in BOXES]], dtype=np.float32)),
        const("classes_const", np.array([[c for _, c, _ in BOXES]], dtype=np.float32)),
        const("num_const", np.array([n], dtype=np.float32)),
        helper.make_node("Mul", ["boxes_const", "one_box"], ["detection_boxes"], name="boxes_mul"),
        helper.make_node("Mul", ["scores_const", "brightness"], ["detection_scores"], name="scores_mul"),
        helper.make_node("Mul", ["classes_const", "one"], ["detection_classes"], name="classes_mul"),
        helper.make_node("Mul", ["num_const", "one_flat"], ["num_detections"], name="num_mul"),
    ]
    return make_model(
        "palette_boxes_batched",
        "Detector-shaped model, dynamic batch: three constant boxes scored by each input's brightness.",
        nodes,
        [helper.make_tensor_value_info("image_tensor", TensorProto.UINT8, ["batch", "height", "width", 3])],
        [helper.make_tensor_value_info("detection_boxes", TensorProto.FLOAT, ["batch", n, 4]),
         helper.make_tensor_value_info("detection_scores", TensorProto.FLOAT, ["batch", n]),
         helper.make_tensor_value_info("detection_classes", TensorProto.FLOAT, ["batch", n]),
         helper.make_tensor_value_info("num_detections", TensorProto.FLOAT, ["batch"])])


def bad_rank3():
    nodes = [
        helper.make_node("Cast", ["image"], ["image_f"], name="to_float", to=TensorProto.FLOAT),
        helper.make_node("ArgMax", ["image_f"], ["labels"], name="argmax", axis=-1, keepdims=0),
    ]
    return make_model(
        "bad_rank3", "Rank-3 input with no batch axis (HWC): a model the runner must refuse.",
        nodes, [helper.make_tensor_value_info("image", TensorProto.UINT8, [SIZE, SIZE, 3])],
        [helper.make_tensor_value_info("labels", TensorProto.INT64, [SIZE, SIZE])])


MODELS = {
    "palette_logits_nchw.onnx": logits_nchw,
    "palette_logits_half_nchw.onnx": logits_half_nchw,
    "palette_labels_nhwc.onnx": labels_nhwc,
    "palette_labels_any_size.onnx": labels_nhwc_any_size,
    "palette_boxes.onnx": boxes,
    "palette_masks.onnx": masks,
    "palette_logits_half_batched.onnx": logits_half_batched,
    "palette_boxes_batched.onnx": boxes_batched,
    "bad_rank3.onnx": bad_rank3,
}


# --- verification (needs onnxruntime) ------------------------------------------------------

def split_image_u8():
    """32x32 NHWC uint8: left half car red, right half road gray."""
    img = np.empty((1, SIZE, SIZE, 3), dtype=np.uint8)
    img[:, :, : SIZE // 2] = PALETTE[CAR][1]
    img[:, :, SIZE // 2:] = PALETTE[ROAD][1]
    return img


def stripes_image_u8():
    """32x32 NHWC uint8: row r painted with the centroid of class r % 7."""
    img = np.empty((1, SIZE, SIZE, 3), dtype=np.uint8)
    for r in range(SIZE):
        img[:, r] = PALETTE[r % NUM_CLASSES][1]
    return img


def to_nchw_f32(img):
    return (img.astype(np.float32) / 255.0).transpose(0, 3, 1, 2).copy()


def expect(cond, what):
    if not cond:
        raise SystemExit(f"verify FAILED: {what}")


def verify(out_dir):
    import onnxruntime as ort

    def run(fname, feeds):
        sess = ort.InferenceSession(os.path.join(out_dir, fname), providers=["CPUExecutionProvider"])
        expect(sorted(i.name for i in sess.get_inputs()) == sorted(feeds), f"{fname}: inputs")
        return {o.name: v for o, v in zip(sess.get_outputs(), sess.run(None, feeds))}

    split_u8, stripes_u8 = split_image_u8(), stripes_image_u8()
    split, stripes = to_nchw_f32(split_u8), to_nchw_f32(stripes_u8)
    half = SIZE // 2
    split_labels = np.zeros((1, SIZE, SIZE), dtype=np.int64)
    split_labels[:, :, :half] = CAR
    stripes_labels = np.broadcast_to((np.arange(SIZE) % NUM_CLASSES)[None, :, None], (1, SIZE, SIZE))
    lines = []

    logits = run("palette_logits_nchw.onnx", {"image": split})["logits"]
    expect(logits.shape == (1, NUM_CLASSES, SIZE, SIZE) and logits.dtype == np.float32, "logits shape")
    expect(np.array_equal(logits.argmax(axis=1), split_labels), "logits argmax (split)")
    got = run("palette_logits_nchw.onnx", {"image": stripes})["logits"].argmax(axis=1)
    expect(np.array_equal(got, stripes_labels), "logits argmax (stripes)")
    lines.append(f"palette_logits_nchw       logits {logits.shape}: argmax car={int((logits.argmax(1) == CAR).sum())} "
                 f"road={int((logits.argmax(1) == ROAD).sum())}; all 7 centroids map to themselves")

    logits = run("palette_logits_half_nchw.onnx", {"image": split})["logits"]
    expect(logits.shape == (1, NUM_CLASSES, half, half), "half logits shape")
    want = np.zeros((1, half, half), dtype=np.int64)
    want[:, :, : half // 2] = CAR
    expect(np.array_equal(logits.argmax(axis=1), want), "half logits argmax")
    lines.append(f"palette_logits_half_nchw  logits {logits.shape}: argmax car={int((logits.argmax(1) == CAR).sum())} "
                 f"road={int((logits.argmax(1) == ROAD).sum())}")

    labels = run("palette_labels_nhwc.onnx", {"pixels": split_u8})["labels"]
    expect(labels.shape == (1, SIZE, SIZE) and labels.dtype == np.int64, "labels shape/dtype")
    expect(np.array_equal(labels, split_labels), "labels (split)")
    expect(np.array_equal(run("palette_labels_nhwc.onnx", {"pixels": stripes_u8})["labels"], stripes_labels),
           "labels (stripes)")
    lines.append(f"palette_labels_nhwc       labels {labels.shape} int64: car={int((labels == CAR).sum())} "
                 f"road={int((labels == ROAD).sum())}; all 7 centroids map to themselves")

    det = run("palette_boxes.onnx", {"image_tensor": np.full((1, 24, 40, 3), 77, dtype=np.uint8)})
    expect(np.array_equal(det["detection_boxes"], np.array([[b for b, _, _ in BOXES]], dtype=np.float32)), "boxes")
    expect(np.array_equal(det["detection_scores"], np.array([[s for _, _, s in BOXES]], dtype=np.float32)), "scores")
    expect(np.array_equal(det["detection_classes"], np.array([[c for _, c, _ in BOXES]], dtype=np.float32)),
           "classes")
    expect(np.array_equal(det["num_detections"], np.array([len(BOXES)], dtype=np.float32)), "num_detections")
    det2 = run("palette_boxes.onnx", {"image_tensor": split_u8})
    expect(all(np.array_equal(det[k], det2[k]) for k in det), "boxes independent of input size")
    lines.append(f"palette_boxes             1x24x40x3 and 1x32x32x3 -> boxes {det['detection_boxes'].tolist()} "
                 f"scores {det['detection_scores'].tolist()} classes {det['detection_classes'].tolist()} "
                 f"num {det['num_detections'].tolist()}")

    m = run("palette_masks.onnx", {"image": split})
    expect(m["masks"].shape == (2, 1, SIZE, SIZE) and m["masks"].dtype == np.float32, "masks shape")
    want = np.zeros((2, 1, SIZE, SIZE), dtype=np.float32)
    want[0, 0, :, :half] = 1.0
    expect(np.array_equal(m["masks"], want), "masks (split)")
    expect(np.array_equal(m["mask_classes"], np.array([CAR, TRAFFIC_CONE], dtype=np.int64)), "mask_classes")
    expect(np.array_equal(m["mask_scores"], np.array([0.9, 0.7], dtype=np.float32)), "mask_scores")
    ms = run("palette_masks.onnx", {"image": stripes})["masks"]
    expect(np.array_equal(ms[0, 0], (stripes_labels[0] == CAR).astype(np.float32)), "car mask (stripes)")
    expect(np.array_equal(ms[1, 0], (stripes_labels[0] == TRAFFIC_CONE).astype(np.float32)), "cone mask (stripes)")
    lines.append(f"palette_masks             masks {m['masks'].shape}: car px={int(m['masks'][0].sum())} "
                 f"cone px={int(m['masks'][1].sum())} (stripes: {int(ms[0].sum())}/{int(ms[1].sum())}); "
                 f"classes {m['mask_classes'].tolist()} scores {m['mask_scores'].tolist()}")

    stacked = np.concatenate([split, stripes, split[:, :, :, ::-1]])
    logits = run("palette_logits_half_batched.onnx", {"image": stacked})["logits"]
    expect(logits.shape == (3, NUM_CLASSES, half, half), "batched half logits shape")
    for i in range(3):
        alone = run("palette_logits_half_nchw.onnx", {"image": stacked[i:i + 1]})["logits"]
        expect(np.allclose(logits[i:i + 1], alone, atol=1e-6), f"batched half logits, input {i}")
    lines.append(f"palette_logits_half_batched logits {logits.shape}: each input as palette_logits_half_nchw alone")

    yellow = np.full((1, 24, 40, 3), PALETTE[PERSON][1], dtype=np.uint8)
    dark = np.full((1, 24, 40, 3), 40, dtype=np.uint8)
    det = run("palette_boxes_batched.onnx", {"image_tensor": np.concatenate([yellow, dark, yellow])})
    expect(det["detection_boxes"].shape == (3, len(BOXES), 4), "batched boxes shape")
    expect(det["num_detections"].tolist() == [len(BOXES)] * 3, "batched num_detections")
    base = np.array([s for _, _, s in BOXES], dtype=np.float32)
    for i, mean in enumerate((170.0, 40.0, 170.0)):
        expect(np.allclose(det["detection_scores"][i], base * mean / 255.0, atol=1e-6), f"batched scores, input {i}")
    lines.append(f"palette_boxes_batched     yellow, dark, yellow -> scores {np.round(det['detection_scores'], 3).tolist()}")

    labels = run("bad_rank3.onnx", {"image": stripes_u8[0]})["labels"]
    expect(labels.shape == (SIZE, SIZE) and labels.dtype == np.int64, "bad_rank3 shape")
    expect(np.array_equal(labels, stripes_u8[0].argmax(axis=-1)), "bad_rank3 labels")
    lines.append(f"bad_rank3                 labels {labels.shape} int64 = argmax over RGB")

    print("verify OK (onnxruntime %s)" % ort.__version__)
    for line in lines:
        print("  " + line)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="fixtures/models",
                    help="output folder, relative to the repository root (default: fixtures/models)")
    ap.add_argument("--verify", action="store_true", help="run each model with onnxruntime and check it")
    args = ap.parse_args()
    out_dir = os.path.join(REPO_ROOT, args.out)
    os.makedirs(out_dir, exist_ok=True)
    for fname, build in MODELS.items():
        with open(os.path.join(out_dir, fname), "wb") as f:
            f.write(build().SerializeToString())
        print(f"wrote {os.path.relpath(os.path.join(out_dir, fname), REPO_ROOT)}")
    if args.verify:
        verify(out_dir)


if __name__ == "__main__":
    main()
