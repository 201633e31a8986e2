/*
 * vla.h: C API of vla-edge, an edge runtime for OpenVLA vision-language-action policies.
 *
 * Link with libvla_capi.so (cdylib) or libvla_capi.a (staticlib; add -lpthread -ldl -lm -lrt).
 *
 * Every function returns a vla_status (VLA_OK on success). On failure vla_last_error() gives a
 * human-readable message for the calling thread. No call lets a Rust panic escape: it becomes
 * VLA_ERR_PANIC. Every pointer argument is checked for NULL (VLA_ERR_NULL_POINTER).
 *
 *   vla_policy *p = NULL;
 *   if (vla_policy_load("models/openvla-7b", "cpu", NULL, &p) != VLA_OK) {
 *       fprintf(stderr, "load: %s\n", vla_last_error());
 *       return 1;
 *   }
 *   vla_action a;
 *   if (vla_policy_predict(p, pixels, 224, 224, 0, VLA_ENCODING_RGB8, "pick up the cup", &a) == VLA_OK)
 *       printf("dx %f gripper %f\n", a.values[0], a.values[6]);
 *   vla_policy_free(p);
 */
#ifndef VLA_H
#define VLA_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define VLA_ACTION_DIM 7
/* Largest accepted image width or height. */
#define VLA_MAX_SIDE 32768

typedef enum vla_status {
    VLA_OK = 0,
    VLA_ERR_NULL_POINTER = 1,     /* a required pointer argument is NULL */
    VLA_ERR_INVALID_ARGUMENT = 2, /* a string is not UTF-8, unknown device name */
    VLA_ERR_BAD_ENCODING = 3,     /* encoding is not a vla_encoding */
    VLA_ERR_IMAGE = 4,            /* zero or too large width/height, stride shorter than a row */
    VLA_ERR_INSTRUCTION = 5,      /* empty, too long (> 4096 bytes) or not UTF-8 */
    VLA_ERR_LOAD = 6,             /* model directory missing or invalid, unknown unnorm key */
    VLA_ERR_INFERENCE = 7,        /* the prediction failed */
    VLA_ERR_PANIC = 8             /* internal error caught at the boundary (a bug: report it) */
} vla_status;

/* Pixel layouts, as in ROS sensor_msgs/Image encodings. */
typedef enum vla_encoding {
    VLA_ENCODING_RGB8 = 1,
    VLA_ENCODING_BGR8 = 2,
    VLA_ENCODING_RGBA8 = 3, /* alpha ignored */
    VLA_ENCODING_BGRA8 = 4, /* alpha ignored */
    VLA_ENCODING_MONO8 = 5  /* grey, replicated to R = G = B */
} vla_encoding;

/* One action: values = [dx, dy, dz, droll, dpitch, dyaw, gripper] in the units of the dataset
 * statistics chosen at load time; tokens = the generated token ids. */
typedef struct vla_action {
    float values[VLA_ACTION_DIM];
    uint32_t tokens[VLA_ACTION_DIM];
} vla_action;

/* Opaque. One policy may be used from several threads: predictions on it are serialised. */
typedef struct vla_policy vla_policy;

/* Loads a model directory (config.json, tokenizer.json, *.safetensors, ...).
 * device: "cpu", "cuda" or "cuda:N"; NULL means "cpu".
 * unnorm_key_or_null: dataset whose statistics un-normalize actions; NULL picks the model's only
 * one (an error if it has several).
 * On success *out is the new policy; on failure *out is NULL. */
vla_status vla_policy_load(const char *model_dir, const char *device, const char *unnorm_key_or_null,
                           vla_policy **out);

/* vla_policy_load_with_flags flag: OpenVLA's LIBERO eval conventions (180° rotation, JPEG round trip
 * when the library was built with cargo feature `jpeg`, TF Lanczos resize and center crop of the
 * frame; gripper binarized to ±1, -1 = open). A static library built with `jpeg` also needs
 * -lturbojpeg. */
#define VLA_LOAD_LIBERO 1u

/* vla_policy_load with flags: 0 or VLA_LOAD_LIBERO; an unknown bit is VLA_ERR_INVALID_ARGUMENT. */
vla_status vla_policy_load_with_flags(const char *model_dir, const char *device, const char *unnorm_key_or_null,
                                      uint32_t flags, vla_policy **out);

/* Predicts one action for one frame and one instruction (UTF-8, NUL-terminated).
 * rgb: height rows of width pixels in `encoding`, rows `stride` bytes apart (0: tightly packed);
 * the buffer must hold at least stride * (height - 1) + width * bytes_per_pixel bytes.
 * On failure *out is zeroed. */
vla_status vla_policy_predict(vla_policy *policy, const uint8_t *rgb, uint32_t width, uint32_t height,
                              uint32_t stride, int encoding, const char *instruction, vla_action *out);

/* Runs two actions on a gray frame with `instruction` (kernels compiled, GEMM tiles tuned, on CUDA
 * the action graph recorded for this prompt length), so that a control loop's first frame runs at
 * full speed. ms_out_or_null: if not NULL, receives the warm-up's wall time in milliseconds. */
vla_status vla_policy_warm_up(vla_policy *policy, const char *instruction, double *ms_out_or_null);

/* Frees a policy; NULL is a no-op. */
void vla_policy_free(vla_policy *policy);

/* Message of the last failed call on this thread; "" after a call that succeeded. Never NULL;
 * valid until the next vla_* call on the same thread. */
const char *vla_last_error(void);

/* Static name of a status code ("VLA_OK", "VLA_ERR_IMAGE", ...). */
const char *vla_status_name(int status);

/* Library version, e.g. "0.1.0". */
const char *vla_version(void);

#ifdef __cplusplus
}
#endif

#endif /* VLA_H */
