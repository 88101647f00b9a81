/*
 * covis.c: the co-visible regions of two images through the samatcher C ABI.
 *
 *   cargo build -p samatcher-capi --release
 *   cc -std=c99 -Wall -I include examples/c/covis.c -L target/release -lsamatcher_capi \
 *      -Wl,-rpath,"$PWD/target/release" -o covis
 *   ./covis MODEL.safetensors IMG0 IMG1 [auto|gpu|gpu:N|cpu]
 *
 * (without the -rpath: LD_LIBRARY_PATH=target/release ./covis ...; a test model:
 * samatcher make-test-model -o tiny.safetensors). "auto": a real GPU, else the CPU backend.
 *
 * Prints one line per view: size, model box, refined box, predicted IoU, mask pixels > 0.5.
 */
#include <stdio.h>
#include <stdlib.h>

#include "samatcher.h"

static int fail(const char *what, int rc) {
    fprintf(stderr, "covis: %s failed (%d): %s\n", what, rc, samatcher_last_error());
    return 1;
}

int main(int argc, char **argv) {
    if (argc < 4 || argc > 5) {
        fprintf(stderr, "usage: %s MODEL IMG0 IMG1 [DEVICE]\n", argv[0]);
        return 2;
    }
    const char *device = argc == 5 ? argv[4] : "auto";
    samatcher_model *model = NULL;
    int rc = samatcher_open(argv[1], NULL, device, &model);
    if (rc != SAMATCHER_OK) return fail("samatcher_open", rc);
    printf("samatcher %s on %s (%s), model input %u\n", samatcher_version(),
           samatcher_model_adapter(model), samatcher_model_backend(model),
           samatcher_model_image_size(model));

    samatcher_image img[2] = {{0}};
    for (int i = 0; i < 2; i++) {
        rc = samatcher_load_rgb8(argv[2 + i], &img[i]);
        if (rc != SAMATCHER_OK) {
            samatcher_image_free(&img[0]);
            samatcher_close(model);
            return fail("samatcher_load_rgb8", rc);
        }
    }

    samatcher_covis_options opt;
    samatcher_covis_options_init(&opt);
    samatcher_covis_result res;
    rc = samatcher_covis_rgb8(model, img[0].data, img[0].width, img[0].height, img[1].data,
                              img[1].width, img[1].height, &opt, &res);
    samatcher_image_free(&img[0]);
    samatcher_image_free(&img[1]);
    if (rc != SAMATCHER_OK) {
        samatcher_close(model);
        return fail("samatcher_covis_rgb8", rc);
    }
    for (int v = 0; v < 2; v++) {
        const samatcher_view *r = &res.views[v];
        size_t on = 0;
        for (size_t i = 0; i < (size_t)r->width * r->height; i++) on += r->mask[i] > 127;
        printf("view %d: %ux%u box [%.3f, %.3f, %.3f, %.3f] refined [%.3f, %.3f, %.3f, %.3f] "
               "iou %.4f mask>0.5 %zu px\n",
               v, r->width, r->height, r->model_box[0], r->model_box[1], r->model_box[2],
               r->model_box[3], r->refined_box[0], r->refined_box[1], r->refined_box[2],
               r->refined_box[3], r->iou_selected, on);
    }
    printf("degenerate %d, total %.1f ms (forward %.1f ms)\n", res.degenerate,
           res.timings.total_ms, res.timings.forward_ms);
    samatcher_covis_result_free(&res);
    samatcher_close(model);
    return 0;
}
