/* README's C example: one frame of the bundled MMVR sample through the bundled model. */
#include <stdio.h>
#include <stdlib.h>

#include "raptr.h"

int main(void) {
    RaptrModel *model;
    RaptrModelInfo info;
    if (raptr_model_load("weights/bundled/model.safetensors", "weights/fixtures/calib.json",
                         2 /* workers */, &model) != RAPTR_OK ||
        raptr_model_info(model, &info) != RAPTR_OK) {
        fprintf(stderr, "%s\n", raptr_last_error());
        return 1;
    }
    /* A frame: the horizontal view's floats row by row, then the vertical view's. */
    size_t hor_len = info.hor_rows * info.hor_cols, ver_len = info.ver_rows * info.ver_cols;
    float *hor = malloc(hor_len * sizeof(float)), *ver = malloc(ver_len * sizeof(float));
    FILE *f = fopen("weights/bundled/sample-mmvr-00383.f32", "rb");
    if (f == NULL || fread(hor, sizeof(float), hor_len, f) != hor_len ||
        fread(ver, sizeof(float), ver_len, f) != ver_len) {
        fprintf(stderr, "cannot read the frame\n");
        return 1;
    }
    fclose(f);

    RaptrStream *stream;
    RaptrResult *result;
    raptr_stream_new(model, 0.5f, &stream); /* the stream keeps the model alive */
    if (raptr_stream_push(stream, 0, hor, hor_len, ver, ver_len, &result) != RAPTR_OK) {
        fprintf(stderr, "%s\n", raptr_last_error());
        return 1;
    }
    double *world = malloc(3 * info.joints * sizeof(double));
    for (size_t i = 0; i < raptr_result_count(result); i++) {
        float score;
        uint64_t track;
        raptr_result_pose(result, i, &score, world, 3 * info.joints); /* world joints, metres */
        raptr_result_track(result, i, &track);                        /* the person across frames */
        printf("person %llu: %.2f at (%.2f, %.2f, %.2f) m\n", (unsigned long long)track, score,
               world[0], world[1], world[2]);
    }
    puts(raptr_result_json(result)); /* or all of it as JSON */
    raptr_result_free(result);
    raptr_stream_free(stream);
    raptr_model_free(model);
    free(world);
    free(hor);
    free(ver);
    return 0;
}
