/* Loads a .mgw model and two binary PGM (P5) grayscale images, matches them through the MatchGS
 * C API and prints the matches. Build (from the repository root):
 *
 *   cargo rustc --release -p matchgs --lib --crate-type staticlib
 *   cc -O2 -Wall -Wextra -Iruntime/include examples/c/match_pair.c target/release/libmatchgs.a \
 *      -lpthread -ldl -lm -o target/match_pair_c
 *   target/match_pair_c models/matchgs_default.mgw examples/data/pair_a.pgm examples/data/pair_b.pgm
 *
 * The library never allocates: this program owns the weights buffer, the workspace and the
 * output array, and frees them. */
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "matchgs.h"

/* A minimal executor for matchgs_match_parallel: per region, one extra POSIX thread and the
 * calling thread claim task indices from an atomic counter (an RTOS would use its own threads). */
typedef struct {
    atomic_size_t next;
    size_t n;
    void (*task)(void *, size_t);
    void *task_context;
} Region;

static void *worker(void *arg) {
    Region *r = arg;
    for (size_t i; (i = atomic_fetch_add(&r->next, 1)) < r->n;) r->task(r->task_context, i);
    return NULL;
}

static void run_two_threads(void *context, size_t n, void (*task)(void *, size_t), void *task_context) {
    (void)context;
    Region r = {.n = n, .task = task, .task_context = task_context};
    atomic_init(&r.next, 0);
    pthread_t t;
    int spawned = pthread_create(&t, NULL, worker, &r) == 0;
    worker(&r); /* if the thread could not start, the calling thread does everything */
    if (spawned) pthread_join(t, NULL);
}

/* Reads a whole file into a 64-byte aligned buffer (the weights must be at least 4-aligned). */
static uint8_t *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) return NULL;
    if (fseek(f, 0, SEEK_END) != 0) { fclose(f); return NULL; }
    long n = ftell(f);
    if (n < 0 || fseek(f, 0, SEEK_SET) != 0) { fclose(f); return NULL; }
    size_t cap = ((size_t)n + 63) / 64 * 64;
    uint8_t *buf = aligned_alloc(64, cap ? cap : 64);
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) { free(buf); buf = NULL; }
    fclose(f);
    *len = (size_t)n;
    return buf;
}

/* Parses a binary 8-bit PGM ("P5 W H 255\n" + pixels). Returns the pixel pointer inside `file`. */
static const uint8_t *parse_pgm(const uint8_t *file, size_t len, uint32_t *w, uint32_t *h) {
    unsigned width = 0, height = 0, maxval = 0;
    int consumed = 0;
    char head[64] = {0};
    memcpy(head, file, len < sizeof head - 1 ? len : sizeof head - 1);
    if (sscanf(head, "P5 %u %u %u%n", &width, &height, &maxval, &consumed) != 3 || maxval != 255) return NULL;
    size_t offset = (size_t)consumed + 1; /* one whitespace byte after maxval */
    if (offset + (size_t)width * height > len) return NULL;
    *w = width;
    *h = height;
    return file + offset;
}

static int fail(const char *what, MatchgsStatus s) {
    fprintf(stderr, "match_pair: %s: %s\n", what, matchgs_error_message((int32_t)s));
    return 1;
}

int main(int argc, char **argv) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s MODEL.mgw IMAGE0.pgm IMAGE1.pgm\n", argv[0]);
        return 2;
    }
    printf("matchgs %s\n", matchgs_version());
    size_t wlen = 0, len0 = 0, len1 = 0;
    uint8_t *weights = read_file(argv[1], &wlen);
    uint8_t *file0 = read_file(argv[2], &len0);
    uint8_t *file1 = read_file(argv[3], &len1);
    int rc = 1;
    void *workspace = NULL;
    MatchgsMatch *matches = NULL;
    if (!weights || !file0 || !file1) {
        fprintf(stderr, "match_pair: cannot read an input file\n");
        goto done;
    }
    MatchgsImage img0, img1;
    img0.data = parse_pgm(file0, len0, &img0.width, &img0.height);
    img1.data = parse_pgm(file1, len1, &img1.width, &img1.height);
    if (!img0.data || !img1.data) {
        fprintf(stderr, "match_pair: inputs must be binary 8-bit PGM (P5) files\n");
        goto done;
    }
    img0.stride = img0.width;
    img1.stride = img1.width;

    MatchgsModel model;
    MatchgsStatus s = matchgs_open(weights, wlen, 1, &model);
    if (s != MATCHGS_STATUS_OK) { rc = fail("open", s); goto done; }
    size_t ws_len = 0;
    s = matchgs_workspace_size(&model, img0.width, img0.height, img1.width, img1.height, &ws_len);
    if (s != MATCHGS_STATUS_OK) { rc = fail("workspace size", s); goto done; }
    workspace = malloc(ws_len);
    size_t capacity = 4096;
    matches = calloc(capacity, sizeof *matches);
    if (!workspace || !matches) { fprintf(stderr, "match_pair: out of memory\n"); goto done; }

    size_t total = 0;
    s = matchgs_match(&model, &img0, &img1, NULL, workspace, ws_len, matches, capacity, &total);
    if (s != MATCHGS_STATUS_OK) { rc = fail("match", s); goto done; }
    size_t shown = total < capacity ? total : capacity;
    printf("workspace %zu bytes\n", ws_len);
    printf("matches %zu\n", total);
    /* Pixel positions in each image, OpenCV convention (pixel centres at integer coordinates). */
    printf("first matches, (x0, y0) -> (x1, y1) in pixels:\n");
    for (size_t k = 0; k < shown && k < 10; k++) {
        printf("  (%.3f, %.3f) -> (%.3f, %.3f)  conf %.4f\n", matches[k].x0, matches[k].y0, matches[k].x1,
               matches[k].y1, matches[k].confidence);
    }
    /* The same pair on two threads: bit-identical matches. */
    MatchgsExecutor exec = {.tasks = 2, .context = NULL, .run = run_two_threads};
    size_t ws2_len = 0;
    s = matchgs_workspace_size_parallel(&model, img0.width, img0.height, img1.width, img1.height, exec.tasks, &ws2_len);
    if (s != MATCHGS_STATUS_OK) { rc = fail("workspace size (2 tasks)", s); goto done; }
    uint8_t *ws2 = malloc(ws2_len);
    MatchgsMatch *m2 = malloc(capacity * sizeof *m2);
    size_t total2 = 0;
    s = (ws2 && m2) ? matchgs_match_parallel(&model, &img0, &img1, NULL, ws2, ws2_len, m2, capacity, &total2, &exec)
                    : MATCHGS_STATUS_INVALID_ARGUMENT;
    int same = s == MATCHGS_STATUS_OK && total2 == total && memcmp(m2, matches, shown * sizeof *m2) == 0;
    printf("two threads: %s\n", same ? "identical matches" : "DIFFERENT");
    /* A frame loop, as a robot runs it: frames img0, img1, img0 pushed through a stream of two
     * slots (previous and current, alternating), each frame's backbone computed once, each frame
     * matched against the previous one; the pair img0 -> img1 gives matchgs_match's matches. */
    if (same && img0.width == img1.width && img0.height == img1.height) {
        const MatchgsImage *frames[3] = {&img0, &img1, &img0};
        MatchgsStreamShape shape = {.width = img0.width, .height = img0.height, .slots = 2, .tasks = 1};
        size_t st_len = 0;
        s = matchgs_stream_workspace_size(&model, shape, &st_len);
        uint8_t *st_ws = s == MATCHGS_STATUS_OK ? malloc(st_len) : NULL;
        if (st_ws) s = matchgs_stream_init(&model, shape, st_ws, st_len);
        if (st_ws && s == MATCHGS_STATUS_OK) s = matchgs_stream_put(&model, shape, st_ws, st_len, 0, frames[0], NULL);
        size_t pairs = 0, found = 0;
        for (uint32_t k = 1; k < 3 && st_ws && s == MATCHGS_STATUS_OK; k++) {
            size_t t_stream = 0;
            s = matchgs_stream_put(&model, shape, st_ws, st_len, k % 2, frames[k], NULL);
            if (s == MATCHGS_STATUS_OK)
                s = matchgs_stream_match(&model, shape, st_ws, st_len, (k - 1) % 2, k % 2, NULL, m2, capacity,
                                         &t_stream, NULL);
            if (s == MATCHGS_STATUS_OK && k == 1)
                same = t_stream == total && memcmp(m2, matches, shown * sizeof *m2) == 0;
            pairs += s == MATCHGS_STATUS_OK;
            found += t_stream;
        }
        printf("stream: %zu frame pairs, %zu matches, first pair %s\n", pairs, found,
               same && s == MATCHGS_STATUS_OK ? "identical to matchgs_match" : "DIFFERENT");
        if (s != MATCHGS_STATUS_OK) same = 0;
        free(st_ws);
    }
    free(ws2);
    free(m2);
    if (!same) { rc = 1; goto done; }
    /* Bad input gives an error code, never a crash. */
    MatchgsImage tiny = img0;
    tiny.width = 16;
    s = matchgs_match(&model, &tiny, &img1, NULL, workspace, ws_len, matches, capacity, &total);
    printf("16-px image: %s\n", matchgs_error_message((int32_t)s));
    s = matchgs_match(&model, &img0, &img1, NULL, workspace, ws_len / 2, matches, capacity, &total);
    printf("half workspace: %s\n", matchgs_error_message((int32_t)s));
    rc = 0;
done:
    free(matches);
    free(workspace);
    free(weights);
    free(file0);
    free(file1);
    return rc;
}
