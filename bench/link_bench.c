/* link_bench.c: the robot's per-packet cost in C (bench/link.py compiles and runs it).
 *
 *   link_bench KEYHEX|- COMMANDHEX COUNT
 *
 * Encodes COUNT telemetry packets, then decodes the command datagram COUNT times (the first
 * decode is accepted or refused by the session binding, the others are duplicates: every one
 * goes through the length, trailer and value checks first, which are the cost). Prints
 * "encode NS decode NS" (nanoseconds per call, CPU time by clock()). C99 and libc only.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "rada_link.h"

static int hexval(int c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    return -1;
}

static long parse_hex(const char *s, uint8_t *out, size_t cap) {
    size_t n = 0;
    if (strcmp(s, "-") == 0) return 0;
    while (s[0] && s[1]) {
        int hi = hexval(s[0]), lo = hexval(s[1]);
        if (hi < 0 || lo < 0 || n >= cap) return -1;
        out[n++] = (uint8_t)(hi * 16 + lo);
        s += 2;
    }
    return s[0] ? -1 : (long)n;
}

int main(int argc, char **argv) {
    uint8_t key[64], cmd[RADA_MAX_PACKET_SIZE], buf[RADA_MAX_PACKET_SIZE];
    long key_len, cmd_len, count, i;
    rada_link link;
    rada_telemetry t;
    rada_packet c;
    clock_t t0;
    double enc, dec;
    volatile size_t sink = 0;
    if (argc != 4) {
        fprintf(stderr, "usage: link_bench KEYHEX|- COMMANDHEX COUNT\n");
        return 2;
    }
    key_len = parse_hex(argv[1], key, sizeof key);
    cmd_len = parse_hex(argv[2], cmd, sizeof cmd);
    count = strtol(argv[3], NULL, 10);
    if (key_len < 0 || cmd_len <= 0 || count <= 0) {
        fprintf(stderr, "link_bench: bad arguments\n");
        return 2;
    }
    rada_link_init_seeded(&link, key_len ? key : NULL, (size_t)key_len, 1u, 0.0);
    memset(&t, 0, sizeof t);
    t.batteries[0] = 14.8f;
    t.batteries[1] = 7.4f;
    t.controller = 2;
    t0 = clock();
    for (i = 0; i < count; ++i) {
        t.timestamp = 0.01 * (double)i;
        sink += rada_telemetry_encode(&link, &t, t.timestamp, buf, sizeof buf);
    }
    enc = (double)(clock() - t0) / CLOCKS_PER_SEC;
    t0 = clock();
    for (i = 0; i < count; ++i)
        sink += (size_t)(-rada_packet_decode(&link, cmd, (size_t)cmd_len, 0.0, &c));
    dec = (double)(clock() - t0) / CLOCKS_PER_SEC;
    printf("encode %.1f decode %.1f\n", 1e9 * enc / (double)count, 1e9 * dec / (double)count);
    return sink == 0 ? 1 : 0;
}
