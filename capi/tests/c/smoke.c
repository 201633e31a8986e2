/* C smoke test of libvla_capi, compiled and run by capi/tests/c_program.rs.
 *
 * usage: smoke MODEL_DIR WIDTH HEIGHT "v0,...,v6" "t0,...,t6" INSTRUCTION "lv0,...,lv6" "lt0,...,lt6"
 * The expected values and tokens come from the Rust test's Policy::predict on the same picture
 * (pixel() below, reproduced in Rust), plain and with the LIBERO options (the last two). Prints one
 * line per check; exits 0 iff all passed. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "vla.h"

static int failures = 0, checks = 0;

#define CHECK(cond, ...)                                                                            \
    do {                                                                                            \
        checks++;                                                                                   \
        if (!(cond)) {                                                                              \
            failures++;                                                                             \
            printf("FAIL %s:%d: ", __FILE__, __LINE__);                                             \
            printf(__VA_ARGS__);                                                                    \
            printf("\n");                                                                           \
        }                                                                                           \
    } while (0)

static uint8_t pixel(uint32_t x, uint32_t y, uint32_t c) {
    return (uint8_t)((x * 31u + y * 17u + c * 85u + ((x ^ y) & 15u) * 5u) & 0xffu);
}

/* A failing call: right status, non-empty message, printed. */
static void expect_error(const char *what, int rc, int want) {
    const char *msg = vla_last_error();
    printf("error %-34s -> %-24s %s\n", what, vla_status_name(rc), msg);
    CHECK(rc == want, "%s: got %s, wanted %s", what, vla_status_name(rc), vla_status_name(want));
    CHECK(msg != NULL && msg[0] != '\0', "%s: empty vla_last_error()", what);
}

static int zeroed(const vla_action *a) {
    for (int i = 0; i < VLA_ACTION_DIM; i++)
        if (a->values[i] != 0.0f || a->tokens[i] != 0) return 0;
    return 1;
}

static void poison(vla_action *a) {
    for (int i = 0; i < VLA_ACTION_DIM; i++) {
        a->values[i] = 1.0f;
        a->tokens[i] = 1;
    }
}

static int matches(const vla_action *a, const float *ev, const uint32_t *et) {
    for (int i = 0; i < VLA_ACTION_DIM; i++)
        if (a->values[i] != ev[i] || a->tokens[i] != et[i]) return 0;
    return 1;
}

static void print_action(const char *what, const vla_action *a) {
    printf("action %-20s values", what);
    for (int i = 0; i < VLA_ACTION_DIM; i++) printf(" %.9g", a->values[i]);
    printf(" tokens");
    for (int i = 0; i < VLA_ACTION_DIM; i++) printf(" %u", a->tokens[i]);
    printf("\n");
}

int main(int argc, char **argv) {
    if (argc != 9) {
        fprintf(stderr, "usage: %s MODEL_DIR WIDTH HEIGHT VALUES TOKENS INSTRUCTION LIBERO_VALUES LIBERO_TOKENS\n",
                argv[0]);
        return 2;
    }
    const char *model = argv[1];
    uint32_t w = (uint32_t)strtoul(argv[2], NULL, 10), h = (uint32_t)strtoul(argv[3], NULL, 10);
    float ev[VLA_ACTION_DIM];
    uint32_t et[VLA_ACTION_DIM];
    char *p = argv[4];
    for (int i = 0; i < VLA_ACTION_DIM; i++) ev[i] = strtof(p, &p), p += (*p == ',');
    p = argv[5];
    for (int i = 0; i < VLA_ACTION_DIM; i++) et[i] = (uint32_t)strtoul(p, &p, 10), p += (*p == ',');
    const char *instruction = argv[6];
    float libero_ev[VLA_ACTION_DIM];
    uint32_t libero_et[VLA_ACTION_DIM];
    p = argv[7];
    for (int i = 0; i < VLA_ACTION_DIM; i++) libero_ev[i] = strtof(p, &p), p += (*p == ',');
    p = argv[8];
    for (int i = 0; i < VLA_ACTION_DIM; i++) libero_et[i] = (uint32_t)strtoul(p, &p, 10), p += (*p == ',');
    printf("vla_version %s\n", vla_version());

    /* --- load errors --- */
    vla_policy *pol = (vla_policy *)0x1;
    expect_error("load(model_dir=NULL)", vla_policy_load(NULL, "cpu", NULL, &pol), VLA_ERR_NULL_POINTER);
    CHECK(pol == NULL, "*out not reset to NULL on failure");
    expect_error("load(out=NULL)", vla_policy_load(model, "cpu", NULL, NULL), VLA_ERR_NULL_POINTER);
    expect_error("load(bad path)", vla_policy_load("/nonexistent/vla-model", "cpu", NULL, &pol), VLA_ERR_LOAD);
    CHECK(strstr(vla_last_error(), "/nonexistent/vla-model") != NULL, "message does not name the path");
    CHECK(pol == NULL, "*out not NULL after a failed load");
    expect_error("load(device=\"tpu\")", vla_policy_load(model, "tpu", NULL, &pol), VLA_ERR_INVALID_ARGUMENT);
    expect_error("load(unnorm_key=\"nope\")", vla_policy_load(model, "cpu", "nope", &pol), VLA_ERR_LOAD);
    expect_error("load(model_dir not UTF-8)", vla_policy_load("\xff\xfe", "cpu", NULL, &pol), VLA_ERR_INVALID_ARGUMENT);

    /* --- load --- */
    int rc = vla_policy_load(model, "cpu", NULL, &pol);
    CHECK(rc == VLA_OK && pol != NULL, "load failed: %s %s", vla_status_name(rc), vla_last_error());
    if (rc != VLA_OK) return 1;
    CHECK(vla_last_error()[0] == '\0', "vla_last_error() not empty after a success");
    vla_policy *pol2 = NULL;
    rc = vla_policy_load(model, NULL, "libero_spatial", &pol2);
    CHECK(rc == VLA_OK && pol2 != NULL, "load(device=NULL, unnorm_key) failed: %s", vla_last_error());

    /* --- warm-up: errors, then one that changes no action below --- */
    double warm_ms = -1.0;
    expect_error("warm_up(policy=NULL)", vla_policy_warm_up(NULL, instruction, &warm_ms), VLA_ERR_NULL_POINTER);
    CHECK(warm_ms == 0.0, "warm_up: *ms_out not reset on failure");
    expect_error("warm_up(instruction=NULL)", vla_policy_warm_up(pol, NULL, NULL), VLA_ERR_NULL_POINTER);
    expect_error("warm_up(instruction=\"\")", vla_policy_warm_up(pol, "", NULL), VLA_ERR_INSTRUCTION);
    rc = vla_policy_warm_up(pol, instruction, &warm_ms);
    CHECK(rc == VLA_OK && warm_ms > 0.0, "warm_up: %s %s (%.3f ms)", vla_status_name(rc), vla_last_error(), warm_ms);
    printf("warm_up %.1f ms\n", warm_ms);

    /* --- predictions: packed RGB, and BGRA with row padding, must both give the expected action --- */
    size_t row3 = (size_t)w * 3, stride4 = (size_t)w * 4 + 16;
    uint8_t *rgb = malloc(row3 * h), *bgra = malloc(stride4 * h);
    memset(bgra, 0x5a, stride4 * h); /* padding bytes must be ignored */
    for (uint32_t y = 0; y < h; y++)
        for (uint32_t x = 0; x < w; x++) {
            uint8_t r = pixel(x, y, 0), g = pixel(x, y, 1), b = pixel(x, y, 2);
            uint8_t *q = rgb + y * row3 + x * 3, *s = bgra + y * stride4 + x * 4;
            q[0] = r, q[1] = g, q[2] = b;
            s[0] = b, s[1] = g, s[2] = r, s[3] = 255;
        }
    vla_action a;
    poison(&a);
    rc = vla_policy_predict(pol, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a);
    CHECK(rc == VLA_OK, "predict rgb8: %s %s", vla_status_name(rc), vla_last_error());
    print_action("rgb8", &a);
    CHECK(matches(&a, ev, et), "rgb8 action differs from Policy::predict");
    poison(&a);
    rc = vla_policy_predict(pol, bgra, w, h, (uint32_t)stride4, VLA_ENCODING_BGRA8, instruction, &a);
    CHECK(rc == VLA_OK, "predict bgra8+stride: %s %s", vla_status_name(rc), vla_last_error());
    print_action("bgra8+stride", &a);
    CHECK(matches(&a, ev, et), "bgra8+stride action differs from Policy::predict");
    poison(&a);
    rc = vla_policy_predict(pol2, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a);
    CHECK(rc == VLA_OK && matches(&a, ev, et), "second policy (explicit unnorm key) differs");

    /* --- load flags: 0 is the plain load, VLA_LOAD_LIBERO gives Policy::predict's LIBERO action --- */
    vla_policy *pol3 = NULL;
    expect_error("load_with_flags(flags=0x80)", vla_policy_load_with_flags(model, "cpu", NULL, 0x80u, &pol3),
                 VLA_ERR_INVALID_ARGUMENT);
    CHECK(pol3 == NULL, "load_with_flags(bad flags): *out not NULL");
    rc = vla_policy_load_with_flags(model, "cpu", NULL, 0, &pol3);
    poison(&a);
    CHECK(rc == VLA_OK && vla_policy_predict(pol3, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a) == VLA_OK &&
              matches(&a, ev, et),
          "load_with_flags(0) differs from load: %s", vla_last_error());
    vla_policy_free(pol3);
    pol3 = NULL;
    rc = vla_policy_load_with_flags(model, "cpu", NULL, VLA_LOAD_LIBERO, &pol3);
    CHECK(rc == VLA_OK && pol3 != NULL, "load_with_flags(VLA_LOAD_LIBERO): %s", vla_last_error());
    poison(&a);
    rc = vla_policy_predict(pol3, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a);
    print_action("libero", &a);
    CHECK(rc == VLA_OK && matches(&a, libero_ev, libero_et), "VLA_LOAD_LIBERO action differs from Policy::predict's: %s",
          vla_last_error());
    CHECK(a.values[6] == 1.0f || a.values[6] == -1.0f, "VLA_LOAD_LIBERO gripper %g is not +-1", a.values[6]);
    vla_policy_free(pol3);

    /* --- predict errors: each returns its status, zeroes *out, and leaves the policy usable --- */
    char *long_instr = malloc(100 * 1000 + 1);
    memset(long_instr, 'x', 100 * 1000);
    long_instr[100 * 1000] = '\0';
    struct {
        const char *what;
        vla_policy *p;
        const uint8_t *px;
        uint32_t w, h, stride;
        int enc;
        const char *instr;
        vla_action *out;
        int want;
    } cases[] = {
        {"predict(policy=NULL)", NULL, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_NULL_POINTER},
        {"predict(rgb=NULL)", pol, NULL, w, h, 0, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_NULL_POINTER},
        {"predict(instruction=NULL)", pol, rgb, w, h, 0, VLA_ENCODING_RGB8, NULL, &a, VLA_ERR_NULL_POINTER},
        {"predict(encoding=42)", pol, rgb, w, h, 0, 42, instruction, &a, VLA_ERR_BAD_ENCODING},
        {"predict(encoding=0)", pol, rgb, w, h, 0, 0, instruction, &a, VLA_ERR_BAD_ENCODING},
        {"predict(width=0)", pol, rgb, 0, h, 0, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_IMAGE},
        {"predict(height=0)", pol, rgb, w, 0, 0, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_IMAGE},
        {"predict(width=100000)", pol, rgb, 100000, h, 0, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_IMAGE},
        {"predict(stride<row)", pol, rgb, w, h, (uint32_t)row3 - 1, VLA_ENCODING_RGB8, instruction, &a, VLA_ERR_IMAGE},
        {"predict(instruction=\"\")", pol, rgb, w, h, 0, VLA_ENCODING_RGB8, "", &a, VLA_ERR_INSTRUCTION},
        {"predict(instruction=100 kB)", pol, rgb, w, h, 0, VLA_ENCODING_RGB8, long_instr, &a, VLA_ERR_INSTRUCTION},
        {"predict(instruction not UTF-8)", pol, rgb, w, h, 0, VLA_ENCODING_RGB8, "\xff\xfe pick", &a, VLA_ERR_INSTRUCTION},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        poison(&a);
        rc = vla_policy_predict(cases[i].p, cases[i].px, cases[i].w, cases[i].h, cases[i].stride, cases[i].enc,
                                cases[i].instr, cases[i].out);
        expect_error(cases[i].what, rc, cases[i].want);
        CHECK(zeroed(&a), "%s: *out not zeroed", cases[i].what);
    }
    expect_error("predict(out=NULL)", vla_policy_predict(pol, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, NULL),
                 VLA_ERR_NULL_POINTER);

    poison(&a);
    rc = vla_policy_predict(pol, rgb, w, h, 0, VLA_ENCODING_RGB8, instruction, &a);
    CHECK(rc == VLA_OK && matches(&a, ev, et), "predict after the errors: %s %s", vla_status_name(rc), vla_last_error());
    CHECK(vla_last_error()[0] == '\0', "vla_last_error() not empty after a success");
    CHECK(strcmp(vla_status_name(12345), "VLA_UNKNOWN") == 0, "vla_status_name(12345)");

    vla_policy_free(pol);
    vla_policy_free(pol2);
    vla_policy_free(NULL);
    free(rgb);
    free(bgra);
    free(long_instr);
    printf("SMOKE %s checks=%d failures=%d\n", failures ? "FAILED" : "OK", checks, failures);
    return failures ? 1 : 0;
}
