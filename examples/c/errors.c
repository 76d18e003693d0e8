/* The C ABI's error paths: every failure is a status with a message, and leaves what it was
 * given usable. Built and run by .ci/run like examples/c/stream.c; exits non-zero on the first
 * check that does not hold. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "raptr.h"

static int checks = 0;

#define CHECK(cond)                                                                         \
    do {                                                                                    \
        checks++;                                                                           \
        if (!(cond)) {                                                                      \
            fprintf(stderr, "%s:%d: check failed: %s (last error: %s)\n", __FILE__, __LINE__, \
                    #cond, raptr_last_error());                                             \
            return 1;                                                                       \
        }                                                                                   \
    } while (0)

int main(void) {
    const char *weights = "weights/bundled/model.safetensors";
    const char *calibration = "weights/fixtures/calib.json";
    RaptrModel *model = (RaptrModel *)&checks; /* set to NULL by a failed load */

    CHECK(raptr_model_load("no/such/model.safetensors", calibration, 0, &model) == RAPTR_IO);
    CHECK(model == NULL);
    CHECK(strstr(raptr_last_error(), "no/such/model.safetensors") != NULL);
    CHECK(raptr_model_load(NULL, calibration, 0, &model) == RAPTR_NULL_ARGUMENT);
    CHECK(raptr_model_load(calibration, calibration, 0, &model) == RAPTR_BAD_WEIGHTS);
    CHECK(raptr_model_load(weights, weights, 0, &model) == RAPTR_BAD_CALIBRATION);
    /* A calibration file that cannot be read is an I/O failure, not a bad calibration. */
    CHECK(raptr_model_load(weights, "no/such/calib.json", 0, &model) == RAPTR_IO);
    CHECK(strstr(raptr_last_error(), "no/such/calib.json") != NULL);
    /* More workers than RAPTR_MAX_THREADS is refused before anything is read. */
    CHECK(raptr_model_load(weights, calibration, RAPTR_MAX_THREADS + 1, &model) ==
          RAPTR_INVALID_ARGUMENT);
    CHECK(raptr_model_load(weights, calibration, 100000, &model) == RAPTR_INVALID_ARGUMENT);
    CHECK(strstr(raptr_last_error(), "1024") != NULL);
    CHECK(model == NULL);
    /* An .onnx file that is no ONNX model (or, in a build without the `onnx` feature, any
     * .onnx file) is refused as bad weights naming the file. */
    const char *onnx = "target/raptr-errors-example.onnx";
    FILE *f = fopen(onnx, "w");
    CHECK(f != NULL && fputs("not read", f) >= 0 && fclose(f) == 0);
    CHECK(raptr_model_load(onnx, calibration, 0, &model) == RAPTR_BAD_WEIGHTS);
    CHECK(strstr(raptr_last_error(), onnx) != NULL);
    remove(onnx);
    CHECK(raptr_model_load(weights, calibration, 0, NULL) == RAPTR_NULL_ARGUMENT);

    CHECK(raptr_model_load(weights, calibration, 2, &model) == RAPTR_OK); /* its own 2 workers */
    RaptrModelInfo info;
    CHECK(raptr_model_info(NULL, &info) == RAPTR_NULL_ARGUMENT);
    CHECK(raptr_model_info(model, &info) == RAPTR_OK);
    size_t hor_len = info.hor_rows * info.hor_cols, ver_len = info.ver_rows * info.ver_cols;
    float *hor = calloc(hor_len, sizeof(float)), *ver = calloc(ver_len, sizeof(float));
    /* Varied raw power: a constant frame is a dropped one (RAPTR_BAD_FRAME below). */
    for (size_t i = 0; i < hor_len; i++) hor[i] = 1e7f * (1.0f + (float)(i % 97) / 97.0f);
    for (size_t i = 0; i < ver_len; i++) ver[i] = 1e7f * (1.0f + (float)(i % 89) / 89.0f);

    RaptrStream *stream = NULL;
    CHECK(raptr_stream_new(model, 2.0f, &stream) == RAPTR_INVALID_ARGUMENT);
    CHECK(stream == NULL);
    CHECK(raptr_stream_new(NULL, 0.5f, &stream) == RAPTR_NULL_ARGUMENT);
    CHECK(raptr_stream_new(model, 0.5f, &stream) == RAPTR_OK);

    RaptrResult *result = NULL;
    CHECK(raptr_stream_push(NULL, 0, hor, hor_len, ver, ver_len, &result) == RAPTR_NULL_ARGUMENT);
    CHECK(raptr_stream_push(stream, 0, hor, hor_len - 1, ver, ver_len, &result) ==
          RAPTR_INVALID_ARGUMENT);
    CHECK(strstr(raptr_last_error(), "hor has") != NULL);
    CHECK(raptr_stream_push(stream, 0, hor, hor_len, NULL, ver_len, &result) == RAPTR_NULL_ARGUMENT);
    CHECK(result == NULL);

    CHECK(raptr_stream_push(stream, 5, hor, hor_len, ver, ver_len, &result) == RAPTR_OK);
    CHECK(raptr_result_frame_id(result) == 5);
    float score;
    double world[3];
    CHECK(raptr_result_pose(result, raptr_result_count(result), &score, world, 3) ==
          RAPTR_INVALID_ARGUMENT);
    CHECK(raptr_result_json(result) != NULL && strstr(raptr_result_json(result), "\"frame_id\":5"));
    uint64_t track;
    CHECK(raptr_result_track(result, raptr_result_count(result), &track) == RAPTR_INVALID_ARGUMENT);
    CHECK(raptr_result_track(NULL, 0, &track) == RAPTR_NULL_ARGUMENT);
    raptr_result_free(result);

    /* An older frame id is refused and leaves the stream as it was: the next id works. */
    CHECK(raptr_stream_push(stream, 3, hor, hor_len, ver, ver_len, &result) == RAPTR_BAD_INPUT);
    CHECK(strstr(raptr_last_error(), "must increase") != NULL);
    CHECK(raptr_stream_push(stream, 6, hor, hor_len, ver, ver_len, &result) == RAPTR_OK);
    raptr_result_free(result);

    /* A window of NaN maps (a new recording's first frame fills all T) fails that window, not
     * the stream. */
    CHECK(raptr_stream_reset(stream) == RAPTR_OK);
    CHECK(raptr_stream_reset(NULL) == RAPTR_NULL_ARGUMENT);
    for (size_t i = 0; i < hor_len; i++) hor[i] = NAN;
    CHECK(raptr_stream_push(stream, 7, hor, hor_len, ver, ver_len, &result) ==
          RAPTR_NON_FINITE_INPUT);
    CHECK(result == NULL);
    CHECK(strstr(raptr_last_error(), "frame 7") != NULL);
    for (size_t i = 0; i < hor_len; i++) hor[i] = 1e7f * (1.0f + (float)(i % 97) / 97.0f);
    /* Frame 7 is still in the next window: a bad frame there fails it too, naming frame 7. */
    CHECK(raptr_stream_push(stream, 8, hor, hor_len, ver, ver_len, &result) == RAPTR_BAD_FRAME);
    CHECK(strstr(raptr_last_error(), "frame id 7") != NULL);
    CHECK(raptr_stream_reset(stream) == RAPTR_OK);
    CHECK(raptr_stream_push(stream, 9, hor, hor_len, ver, ver_len, &result) == RAPTR_OK);
    raptr_result_free(result);

    /* A dropped frame (all zeros) fails every window that holds it, naming it, and not the
     * stream: the windows after it are usable again. */
    CHECK(raptr_stream_reset(stream) == RAPTR_OK);
    for (uint64_t id = 10; id < 13; id++) {
        CHECK(raptr_stream_push(stream, id, hor, hor_len, ver, ver_len, &result) == RAPTR_OK);
        raptr_result_free(result);
    }
    float *dropped = calloc(hor_len, sizeof(float));
    CHECK(raptr_stream_push(stream, 13, dropped, hor_len, ver, ver_len, &result) ==
          RAPTR_BAD_FRAME);
    CHECK(strstr(raptr_last_error(), "frame id 13 of the horizontal view") != NULL);
    for (uint64_t id = 14; id < 17; id++) {
        CHECK(raptr_stream_push(stream, id, hor, hor_len, ver, ver_len, &result) ==
              RAPTR_BAD_FRAME);
        CHECK(strstr(raptr_last_error(), "frame id 13") != NULL);
    }
    CHECK(raptr_stream_push(stream, 17, hor, hor_len, ver, ver_len, &result) == RAPTR_OK);
    raptr_result_free(result);
    free(dropped);

    CHECK(raptr_result_count(NULL) == 0);
    CHECK(raptr_result_json(NULL) == NULL);
    raptr_result_free(NULL);
    raptr_stream_free(NULL);
    raptr_model_free(NULL);
    raptr_stream_free(stream);
    raptr_model_free(model);
    free(hor);
    free(ver);
    printf("C ABI error paths: all %d checks hold\n", checks);
    return 0;
}
