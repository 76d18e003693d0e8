/* A radar gateway in C: receives two radars' DCA1000 UDP packets on two loopback ports and
 * prints each frame pair's poses. raptr's live stream does the sockets, the reassembly of the
 * packets by their byte counts, the pairing of the two radars' frames by index, the chains and
 * the model; this program only asks it for the next event. Built by .ci/run against the static
 * library with the radar feature, and fed by `raptr-infer send`:
 *
 *   cargo build --release -p raptr-capi --features radar
 *   cc -std=c11 -Wall -Wextra -Werror -Iinclude examples/c/live.c target/release/libraptr.a \
 *      -lpthread -ldl -lm -o live
 *   ./live 6 &          # prints "listening on udp ports H V"
 *   target/release/raptr-infer send h.bin v.bin --radar weights/radar/iwr1843.json \
 *       --hor-udp 127.0.0.1:H --ver-udp 127.0.0.1:V
 *
 * Arguments: PAIRS [RADAR.json [WEIGHTS [CALIBRATION]]] (defaults: the IWR1843-like
 * description, the bundled model and calibration, MMVR's grid). Ends after PAIRS frame pairs
 * (inferred or lost); fails when nothing arrives for 10 s. Every pair's window is inferred, so
 * the lines equal those of examples/c/radar.c on the same captures. */
#include <string.h>

#include "example.h"

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s PAIRS [RADAR.json [WEIGHTS [CALIBRATION]]]\n", argv[0]);
        return 2;
    }
    unsigned long long wanted = strtoull(argv[1], NULL, 10);
    const char *radar_path = argc > 2 ? argv[2] : "weights/radar/iwr1843.json";
    const char *weights = argc > 3 ? argv[3] : "weights/bundled/model.safetensors";
    const char *calibration = argc > 4 ? argv[4] : "weights/fixtures/calib.json";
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
    double *world = calloc(3 * info.joints, sizeof(double));
    /* A host name, not an IP address and port, is refused, naming it, and leaves no stream. */
    RaptrRadarLive *live = NULL;
    status = raptr_radar_live_new(model, radar_json, NULL, "mmvr", 0.0f, "localhost",
                                  "127.0.0.1:0", true, &live);
    if (status != RAPTR_INVALID_ARGUMENT || live != NULL ||
        strstr(raptr_last_error(), "hor_addr \"localhost\"") == NULL) {
        fprintf(stderr, "a bad address gave status %d: %s\n", (int)status, raptr_last_error());
        return 1;
    }
    /* Port 0: the system picks two free ports, printed for the sender. */
    status = raptr_radar_live_new(model, radar_json, NULL, "mmvr", 0.0f, "127.0.0.1:0",
                                  "127.0.0.1:0", true, &live);
    if (status != RAPTR_OK) return fail("raptr_radar_live_new", status);
    raptr_model_free(model); /* the live stream keeps the model alive */
    free(radar_json);
    printf("listening on udp ports %u %u\n", (unsigned)raptr_radar_live_port(live, 0),
           (unsigned)raptr_radar_live_port(live, 1));
    fflush(stdout);

    unsigned long long pairs = 0, inferred = 0, lost = 0, idle_ms = 0;
    double latency_ms = 0.0;
    while (pairs < wanted) {
        RaptrLiveEvent event;
        RaptrResult *result = NULL;
        status = raptr_radar_live_next(live, 100, &event, &result);
        if (status != RAPTR_OK) return fail("raptr_radar_live_next", status);
        if (event.kind == RAPTR_LIVE_NONE) {
            idle_ms += 100;
            if (idle_ms >= 10000) {
                fprintf(stderr, "nothing arrived for 10 s after %llu of %llu frame pairs\n",
                        pairs, wanted);
                return 1;
            }
            continue;
        }
        idle_ms = 0;
        if (event.kind == RAPTR_LIVE_ENDED) break;
        if (event.kind == RAPTR_LIVE_LOST) {
            printf("frames %llu to %llu lost\n", (unsigned long long)event.frame_id,
                   (unsigned long long)(event.frame_id + event.lost_frames - 1));
            lost += event.lost_frames;
            pairs += event.lost_frames;
            continue;
        }
        pairs++;
        if (event.kind == RAPTR_LIVE_SKIPPED) continue; /* not with every frame inferred */
        status = print_window(result, info.joints, world);
        if (status != RAPTR_OK) return fail("raptr_result_pose", status);
        raptr_result_free(result);
        inferred++;
        latency_ms += event.latency_ms;
    }
    raptr_radar_live_free(live);
    free(world);
    RaptrLiveEvent event;
    RaptrResult *result = NULL;
    if (raptr_radar_live_next(NULL, 0, &event, &result) != RAPTR_NULL_ARGUMENT ||
        event.kind != RAPTR_LIVE_NONE || result != NULL) {
        fprintf(stderr, "a NULL live stream was not refused\n");
        return 1;
    }
    printf("live: %llu frame pairs (%llu inferred, %llu lost), mean latency from the last "
           "packet %.1f ms\n", pairs, inferred, lost, inferred > 0 ? latency_ms / inferred : 0.0);
    return pairs >= wanted && inferred > 0 ? 0 : 1;
}
