/* Replays two DCA1000 captures (raw int16 ADC frames of the horizontal and vertical radars)
 * through raptr's radar stream and prints each window's poses: the chain and the model behind
 * one call a frame pair. Built by .ci/run against the static library with the radar feature:
 *
 *   cargo build --release -p raptr-capi --features radar
 *   target/release/raptr-infer simulate-raw --radar weights/radar/iwr1843.json --person 1 \
 *       --frames 6 --hor h.bin --ver v.bin
 *   cc -std=c11 -Wall -Wextra -Werror -Iinclude examples/c/radar.c target/release/libraptr.a \
 *      -lpthread -ldl -lm -o radar && ./radar h.bin v.bin
 *
 * Arguments: HOR.bin VER.bin [RADAR.json [WEIGHTS [CALIBRATION]]] (defaults: the IWR1843-like
 * description, the bundled model and calibration, MMVR's grid). */
#include "example.h"

int main(int argc, char **argv) {
    if (argc < 3) {
        fprintf(stderr, "usage: %s HOR.bin VER.bin [RADAR.json [WEIGHTS [CALIBRATION]]]\n", argv[0]);
        return 2;
    }
    const char *radar_path = argc > 3 ? argv[3] : "weights/radar/iwr1843.json";
    const char *weights = argc > 4 ? argv[4] : "weights/bundled/model.safetensors";
    const char *calibration = argc > 5 ? argv[5] : "weights/fixtures/calib.json";
    char *radar_json = read_text(radar_path);
    if (radar_json == NULL) {
        perror(radar_path);
        return 1;
    }
    RaptrModel *model = NULL;
    RaptrStatus status = raptr_model_load(weights, calibration, 0, &model);
    if (status != RAPTR_OK) return fail("raptr_model_load", status);
    RaptrModelInfo info;
    status = raptr_model_info(model, &info);
    if (status != RAPTR_OK) return fail("raptr_model_info", status);
    double *world = malloc(3 * info.joints * sizeof(double));
    RaptrRadarStream *stream = NULL;
    status = raptr_radar_stream_new(model, radar_json, NULL, "mmvr", 0.0f, &stream);
    if (status != RAPTR_OK) return fail("raptr_radar_stream_new", status);
    raptr_model_free(model); /* the stream keeps the model alive */
    free(radar_json);

    size_t hor_len = raptr_radar_stream_frame_len(stream, 0);
    size_t ver_len = raptr_radar_stream_frame_len(stream, 1);
    int16_t *hor = malloc(hor_len * sizeof(int16_t)), *ver = malloc(ver_len * sizeof(int16_t));
    FILE *hor_file = fopen(argv[1], "rb"), *ver_file = fopen(argv[2], "rb");
    if (hor == NULL || ver == NULL || hor_file == NULL || ver_file == NULL) {
        perror("captures");
        return 1;
    }
    /* A frame of the wrong length is refused and leaves the stream as it was. */
    RaptrResult *result = NULL;
    status = raptr_radar_stream_push(stream, 0, hor, hor_len - 1, ver, ver_len, &result);
    if (status != RAPTR_BAD_INPUT || result != NULL) {
        fprintf(stderr, "a short frame gave status %d\n", (int)status);
        return 1;
    }
    uint64_t frames = 0;
    while (fread(hor, sizeof(int16_t), hor_len, hor_file) == hor_len &&
           fread(ver, sizeof(int16_t), ver_len, ver_file) == ver_len) {
        status = raptr_radar_stream_push(stream, frames, hor, hor_len, ver, ver_len, &result);
        if (status != RAPTR_OK) return fail("raptr_radar_stream_push", status);
        status = print_window(result, info.joints, world);
        if (status != RAPTR_OK) return fail("raptr_result_pose", status);
        raptr_result_free(result);
        frames++;
    }
    fclose(hor_file);
    fclose(ver_file);
    free(hor);
    free(ver);
    free(world);
    raptr_radar_stream_free(stream);
    if (frames == 0) {
        fprintf(stderr, "no whole frame pair in the captures\n");
        return 1;
    }
    printf("radar stream: %llu frame pairs through the chain and the model\n",
           (unsigned long long)frames);
    return 0;
}
