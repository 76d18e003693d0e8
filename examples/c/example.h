/* What the C examples share: reporting a failed call, reading a text file, printing a window's
 * poses. Each example includes it; it is not part of the library. */
#ifndef RAPTR_EXAMPLE_H
#define RAPTR_EXAMPLE_H

#include <stdio.h>
#include <stdlib.h>

#include "raptr.h"

/* Prints what failed, its status and the library's message; the exit code 1. */
static inline int fail(const char *what, RaptrStatus status) {
    fprintf(stderr, "%s: status %d: %s\n", what, (int)status, raptr_last_error());
    return 1;
}

/* The whole file at `path` as a NUL-terminated string, NULL if it cannot be read. */
static inline char *read_text(const char *path) {
    FILE *file = fopen(path, "rb");
    if (file == NULL) return NULL;
    fseek(file, 0, SEEK_END);
    long size = ftell(file);
    fseek(file, 0, SEEK_SET);
    char *text = size >= 0 ? malloc((size_t)size + 1) : NULL;
    if (text != NULL && fread(text, 1, (size_t)size, file) != (size_t)size) {
        free(text);
        text = NULL;
    }
    if (text != NULL) text[size] = '\0';
    fclose(file);
    return text;
}

/* Prints a window's line: its frame, how many poses, the first's score and first joint in
 * world coordinates (`world` holds 3 * `joints` values). */
static inline RaptrStatus print_window(const RaptrResult *result, size_t joints, double *world) {
    size_t people = raptr_result_count(result);
    float score = 0.0f;
    for (size_t k = 0; k < 3; k++) world[k] = 0.0;
    if (people > 0) { /* the first is the highest-scoring */
        RaptrStatus status = raptr_result_pose(result, 0, &score, world, 3 * joints);
        if (status != RAPTR_OK) return status;
    }
    printf("frame %llu: %zu poses, the first at score %.3f, its first joint at (%.2f, %.2f, "
           "%.2f) m\n", (unsigned long long)raptr_result_frame_id(result), people, score,
           world[0], world[1], world[2]);
    return RAPTR_OK;
}

#endif
