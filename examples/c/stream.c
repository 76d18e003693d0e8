/* Streams 8 frames of the bundled MMVR sample through the bundled model with raptr's C ABI and
 * prints the poses. Built by .ci/run against the static library:
 *
 *   cargo build --release -p raptr-capi
 *   cc -std=c11 -Wall -Wextra -Werror -Iinclude examples/c/stream.c target/release/libraptr.a \
 *      -lpthread -ldl -lm -o stream && ./stream
 *
 * Arguments (all optional): WEIGHTS CALIBRATION FRAME, FRAME being raw little-endian float32,
 * the horizontal view then the vertical one (weights/bundled/sample-mmvr-00383.f32). */
#include <stdio.h>
#include <stdlib.h>

#include "example.h"

/* Reads `n` floats from `file` into a new buffer, NULL on a short file. */
static float *read_floats(FILE *file, size_t n) {
    float *data = malloc(n * sizeof(float));
    if (data != NULL && fread(data, sizeof(float), n, file) != n) {
        free(data);
        return NULL;
    }
    return data;
}

int main(int argc, char **argv) {
    const char *weights = argc > 1 ? argv[1] : "weights/bundled/model.safetensors";
    const char *calibration = argc > 2 ? argv[2] : "weights/fixtures/calib.json";
    const char *frame_path = argc > 3 ? argv[3] : "weights/bundled/sample-mmvr-00383.f32";
    if (raptr_abi_version() != RAPTR_ABI_VERSION) {
        fprintf(stderr, "libraptr has ABI %u, raptr.h %d\n", raptr_abi_version(), RAPTR_ABI_VERSION);
        return 1;
    }
    RaptrModel *model = NULL;
    RaptrStatus status = raptr_model_load(weights, calibration, 0, &model);
    if (status != RAPTR_OK) return fail("raptr_model_load", status);
    RaptrModelInfo info;
    status = raptr_model_info(model, &info);
    if (status != RAPTR_OK) return fail("raptr_model_info", status);
    size_t hor_len = info.hor_rows * info.hor_cols, ver_len = info.ver_rows * info.ver_cols;

    FILE *file = fopen(frame_path, "rb");
    if (file == NULL) {
        perror(frame_path);
        return 1;
    }
    float *hor = read_floats(file, hor_len);
    float *ver = read_floats(file, ver_len);
    fclose(file);
    if (hor == NULL || ver == NULL) {
        fprintf(stderr, "%s: expected %zu + %zu floats\n", frame_path, hor_len, ver_len);
        return 1;
    }

    RaptrStream *stream = NULL;
    status = raptr_stream_new(model, 0.5f, &stream);
    if (status != RAPTR_OK) return fail("raptr_stream_new", status);
    raptr_model_free(model); /* the stream keeps the model alive */
    double *world = malloc(3 * info.joints * sizeof(double));
    for (uint64_t frame = 0; frame < 8; frame++) {
        RaptrResult *result = NULL;
        status = raptr_stream_push(stream, frame, hor, hor_len, ver, ver_len, &result);
        if (status != RAPTR_OK) return fail("raptr_stream_push", status);
        size_t people = raptr_result_count(result);
        printf("frame %llu: %zu people\n", (unsigned long long)raptr_result_frame_id(result), people);
        for (size_t i = 0; i < people; i++) {
            float score;
            status = raptr_result_pose(result, i, &score, world, 3 * info.joints);
            if (status != RAPTR_OK) return fail("raptr_result_pose", status);
            uint64_t track = 0;
            raptr_result_track(result, i, &track);
            printf("  person %zu (track %llu): score %.3f, first joint at (%.3f, %.3f, %.3f) m\n", i,
                   (unsigned long long)track, score, world[0], world[1], world[2]);
        }
        if (frame == 7) printf("as JSON: %.160s...\n", raptr_result_json(result));
        raptr_result_free(result);
    }
    free(world);
    free(hor);
    free(ver);
    raptr_stream_free(stream);
    return 0;
}
