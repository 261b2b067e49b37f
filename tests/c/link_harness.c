/* link_harness.c: drives static/c/rada_link.c for tests/test_c_link.py, one command per line on
 * stdin, one answer line per command on stdout (flushed), so a Python test can run it in
 * lockstep with a Python Endpoint.
 *
 *   init KEYHEX|- SEED|- NOW  rada_link_init_seeded (SEED decimal) or rada_link_init at NOW;
 *                             "ok"
 *   tick NOW                  rada_link_tick: "ok"
 *   state                     "state my_session my_challenge previous_challenge has_peer
 *                              peer_session peer_challenge tx_seq accepted d1 .. d18"
 *   pkt HEX|- NOW             decode a datagram ("-": empty) at NOW: "accept command seq
 *                              timestamp psi_ref xdot_ref ydot_ref stop heartbeat drawn_at",
 *                              "accept update seq timestamp id transfer index count total used
 *                              DATAHEX", "accept rollback seq timestamp from_id transfer"
 *                              (%.17g, %llu) or "drop REASON"
 *   tel NOW TS Y*5 POS*2 U*5 MOTORS*8 REFS*5 BAT*2 CONTROLLER FLAGS LAST_CMD CONTROLLER_ID
 *       SWAP_TIME UPDATE_ID TRANSFER STATE REASON CHUNKS
 *                             encode telemetry at NOW: "tel HEX"
 *   telcap CAP                encode a zero telemetry into a CAP-byte buffer: "size N"
 *   refs HAVE PSI XD YD STOP RECEIVED_AT NOW TIMEOUT DRAWN_AT HOLD
 *                             the heartbeat rule: "refs LOST R0 R1 R2"
 *   times                     the header's times: "times RATE_HZ HEARTBEAT_TIMEOUT HOLD
 *                              CHALLENGE_PERIOD AGE_BOUND" (%.17g)
 *   sha HEX                   "sha DIGEST"
 *   sharep HEX COUNT          SHA-256 of HEX repeated COUNT times, fed in pieces: "sha DIGEST"
 *   hmac KEYHEX MSGHEX        "hmac MAC"
 *   name CODE                 "name NAME"
 *   fuzz SEED COUNT           decode COUNT random datagrams (half with a valid header prefix),
 *                             "fuzz ACCEPTED BAD" (BAD: results outside the codes; must be 0)
 *   edges                     decode with NULL/short buffers (and a NULL link), encode with NULL
 *                             pointers and into every cap below the size: "edges OK" or
 *                             "edges FAIL"
 *   parse HEX CHECK ID        rada_controller_parse of a blob (CHECK 1: against update id ID):
 *                             "parse REASON"
 *   obinit HEX DEG S          the robot's controllers on the built-in blob HEX, the watchdog's
 *                             limit DEG and window S: "ok" or "parse REASON"
 *   obchunk ID TRANSFER INDEX COUNT TOTAL HEX   queue an update chunk: "ok"
 *   obroll FROM TRANSFER      queue a rollback request: "ok"
 *   obperiod NOW FALLEN R*5 Y*5
 *                             one period with the queued packets: "period U*5 M*8 CODE ID
 *                             SWAP UID TRANSFER STATE REASON CHUNKS"
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "rada_link.h"

#define LINE_MAX_CHARS 65536
#define BUF_MAX 32768

static int hexval(int c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Parse hex (or "-" for empty) into out; returns the length, or -1. */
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

/* The challenge before the last redraw (the current one before any): the ring's second newest. */
static uint64_t previous_challenge(const rada_link *link) {
    if (link->ring_used < 2) return link->my_challenge;
    return link->ring[(link->ring_head + RADA_CHALLENGE_MEMORY - 1) % RADA_CHALLENGE_MEMORY]
        .challenge;
}

static void print_hex(const char *tag, const uint8_t *p, size_t n) {
    size_t i;
    if (tag[0]) printf("%s ", tag);
    for (i = 0; i < n; ++i) printf("%02x", p[i]);
    if (n == 0) printf("-");
    printf("\n");
}


int main(void) {
    static char line[LINE_MAX_CHARS];
    static uint8_t buf[BUF_MAX], buf2[BUF_MAX];
    static rada_link link;
    static rada_packet pk;
    static rada_onboard ob;
    static rada_controller ctl;
    static rada_scratch scratch;
    static rada_packet queue[64];
    size_t nq = 0;
    rada_link_init_seeded(&link, NULL, 0, 1, 0.0);
    while (fgets(line, sizeof line, stdin) != NULL) {
        char *tok[64];
        int nt = 0;
        char *p = line;
        size_t L = strlen(line);
        if (L > 0 && line[L - 1] != '\n' && !feof(stdin)) {
            printf("error line too long\n");
            return 2;
        }
        while (nt < 64) {
            while (*p == ' ' || *p == '\n' || *p == '\r') *p++ = '\0';
            if (!*p) break;
            tok[nt++] = p;
            while (*p && *p != ' ' && *p != '\n' && *p != '\r') ++p;
        }
        if (nt == 0) continue;
        if (strcmp(tok[0], "init") == 0 && nt == 4) {
            long n = parse_hex(tok[1], buf, sizeof buf);
            double now = strtod(tok[3], NULL);
            if (n < 0) { printf("error hex\n"); return 2; }
            if (strcmp(tok[2], "-") == 0)
                rada_link_init(&link, n ? buf : NULL, (size_t)n, now);
            else
                rada_link_init_seeded(&link, n ? buf : NULL, (size_t)n,
                                      strtoull(tok[2], NULL, 10), now);
            printf("ok\n");
        } else if (strcmp(tok[0], "tick") == 0 && nt == 2) {
            rada_link_tick(&link, strtod(tok[1], NULL));
            printf("ok\n");
        } else if (strcmp(tok[0], "state") == 0) {
            int i;
            printf("state %llu %llu %llu %d %llu %llu %lu %lu",
                   (unsigned long long)link.my_session, (unsigned long long)link.my_challenge,
                   (unsigned long long)previous_challenge(&link), link.has_peer,
                   (unsigned long long)link.peer_session,
                   (unsigned long long)link.peer_challenge, (unsigned long)link.tx_seq,
                   (unsigned long)link.accepted);
            for (i = 0; i < RADA_DROP_COUNT; ++i) printf(" %lu", (unsigned long)link.dropped[i]);
            printf("\n");
        } else if (strcmp(tok[0], "pkt") == 0 && nt == 3) {
            long n = parse_hex(tok[1], buf, sizeof buf);
            int r;
            if (n < 0) { printf("error hex\n"); return 2; }
            /* decode from an exact-size copy so ASan sees any read past len */
            {
                uint8_t *exact = buf2 + (BUF_MAX - (size_t)n);
                memmove(exact, buf, (size_t)n);
                r = rada_packet_decode(&link, exact, (size_t)n, strtod(tok[2], NULL), &pk);
            }
            if (r != RADA_ACCEPTED) {
                printf("drop %s\n", rada_drop_name(r));
            } else if (pk.type == RADA_TYPE_COMMAND) {
                const rada_command *c = &pk.command;
                printf("accept command %lu %.17g %.17g %.17g %.17g %d %lu %.17g\n",
                       (unsigned long)c->seq, c->timestamp, c->psi_ref, c->xdot_ref,
                       c->ydot_ref, c->stop, (unsigned long)c->heartbeat, c->drawn_at);
            } else if (pk.type == RADA_TYPE_UPDATE) {
                const rada_update_chunk *u = &pk.update;
                printf("accept update %lu %.17g %llu %lu %u %u %lu %u ", (unsigned long)pk.seq,
                       pk.timestamp, (unsigned long long)u->update_id,
                       (unsigned long)u->transfer, u->index, u->count,
                       (unsigned long)u->total, u->used);
                print_hex("", u->data, u->used);
            } else {
                printf("accept rollback %lu %.17g %llu %lu\n", (unsigned long)pk.seq,
                       pk.timestamp, (unsigned long long)pk.rollback.from_id,
                       (unsigned long)pk.rollback.transfer);
            }
        } else if (strcmp(tok[0], "tel") == 0 &&
                   nt == 1 + 2 + 5 + 2 + 5 + 8 + 5 + 2 + 3 + 7) {
            rada_telemetry t;
            int i, k = 1;
            size_t n;
            double now = strtod(tok[k++], NULL);
            t.timestamp = strtod(tok[k++], NULL);
            for (i = 0; i < 5; ++i) t.y[i] = strtod(tok[k++], NULL);
            for (i = 0; i < 2; ++i) t.positions[i] = strtod(tok[k++], NULL);
            for (i = 0; i < 5; ++i) t.U[i] = strtod(tok[k++], NULL);
            for (i = 0; i < 8; ++i) t.motors[i] = (float)strtod(tok[k++], NULL);
            for (i = 0; i < 5; ++i) t.refs[i] = strtod(tok[k++], NULL);
            for (i = 0; i < 2; ++i) t.batteries[i] = (float)strtod(tok[k++], NULL);
            t.controller = (uint8_t)strtoul(tok[k++], NULL, 10);
            t.flags = (uint16_t)strtoul(tok[k++], NULL, 10);
            t.last_command_seq = (uint32_t)strtoul(tok[k++], NULL, 10);
            t.controller_id = strtoull(tok[k++], NULL, 10);
            t.swap_time = strtod(tok[k++], NULL);
            t.update_id = strtoull(tok[k++], NULL, 10);
            t.update_transfer = (uint32_t)strtoul(tok[k++], NULL, 10);
            t.update_state = (uint8_t)strtoul(tok[k++], NULL, 10);
            t.update_reason = (uint8_t)strtoul(tok[k++], NULL, 10);
            t.update_chunks = (uint16_t)strtoul(tok[k++], NULL, 10);
            n = rada_telemetry_encode(&link, &t, now, buf, RADA_MAX_PACKET_SIZE);
            print_hex("tel", buf, n);
        } else if (strcmp(tok[0], "telcap") == 0 && nt == 2) {
            rada_telemetry t;
            size_t cap = (size_t)strtoul(tok[1], NULL, 10);
            memset(&t, 0, sizeof t);
            if (cap > BUF_MAX) cap = BUF_MAX;
            printf("size %lu\n",
                   (unsigned long)rada_telemetry_encode(&link, &t, 0.0, buf2 + BUF_MAX - cap,
                                                        cap));
        } else if (strcmp(tok[0], "refs") == 0 && nt == 11) {
            rada_command c;
            double r[3];
            int lost;
            memset(&c, 0, sizeof c);
            c.psi_ref = strtod(tok[2], NULL);
            c.xdot_ref = strtod(tok[3], NULL);
            c.ydot_ref = strtod(tok[4], NULL);
            c.stop = atoi(tok[5]);
            c.drawn_at = strtod(tok[9], NULL);
            lost = rada_commanded_refs(atoi(tok[1]) ? &c : NULL, strtod(tok[6], NULL),
                                       strtod(tok[7], NULL), strtod(tok[8], NULL),
                                       strtod(tok[10], NULL), r);
            printf("refs %d %.17g %.17g %.17g\n", lost, r[0], r[1], r[2]);
        } else if (strcmp(tok[0], "times") == 0) {
            printf("times %.17g %.17g %.17g %.17g %.17g\n", RADA_TELEMETRY_RATE_HZ,
                   RADA_HEARTBEAT_TIMEOUT_S, RADA_HOLD_S, RADA_CHALLENGE_PERIOD_S,
                   RADA_AGE_BOUND_S);
        } else if (strcmp(tok[0], "sha") == 0 && nt == 2) {
            uint8_t d[32];
            long n = parse_hex(tok[1], buf, sizeof buf);
            if (n < 0) { printf("error hex\n"); return 2; }
            rada_sha256(buf, (size_t)n, d);
            print_hex("sha", d, 32);
        } else if (strcmp(tok[0], "sharep") == 0 && nt == 3) {
            uint8_t d[32];
            rada_sha256_ctx ctx;
            long n = parse_hex(tok[1], buf, sizeof buf), count = atol(tok[2]), i;
            if (n < 0) { printf("error hex\n"); return 2; }
            rada_sha256_init(&ctx);
            for (i = 0; i < count; ++i) rada_sha256_update(&ctx, buf, (size_t)n);
            rada_sha256_final(&ctx, d);
            print_hex("sha", d, 32);
        } else if (strcmp(tok[0], "hmac") == 0 && nt == 3) {
            uint8_t mac[32];
            long nk = parse_hex(tok[1], buf, sizeof buf);
            long nm = parse_hex(tok[2], buf2, sizeof buf2);
            if (nk < 0 || nm < 0) { printf("error hex\n"); return 2; }
            rada_hmac_sha256(buf, (size_t)nk, buf2, (size_t)nm, mac);
            print_hex("hmac", mac, 32);
        } else if (strcmp(tok[0], "name") == 0 && nt == 2) {
            printf("name %s\n", rada_drop_name(atoi(tok[1])));
        } else if (strcmp(tok[0], "fuzz") == 0 && nt == 3) {
            uint64_t s = strtoull(tok[1], NULL, 10);
            long count = atol(tok[2]), i, accepted = 0, bad = 0;
            for (i = 0; i < count; ++i) {
                uint64_t r = rada_splitmix64(&s);
                size_t n = (r >> 40) & 1u ? (size_t)(r % 1200u) : (size_t)(r % 120u), j;
                uint8_t *exact = buf2 + BUF_MAX - n;
                int code;
                for (j = 0; j < n; ++j) exact[j] = (uint8_t)rada_splitmix64(&s);
                if ((r >> 32) & 1u && n >= 8) {
                    memcpy(exact, "RADA\x03\x00", 6);
                    exact[6] = (uint8_t)(1 + ((r >> 33) & 3u));
                    exact[7] = (uint8_t)((r >> 35) & 1u);
                }
                code = rada_packet_decode(&link, exact, n, (double)i * 0.01, i & 1 ? &pk : NULL);
                if (code == RADA_ACCEPTED) ++accepted;
                else if (code > 0 || code < -RADA_DROP_COUNT) ++bad;
            }
            printf("fuzz %ld %ld\n", accepted, bad);
        } else if (strcmp(tok[0], "edges") == 0) {
            rada_telemetry t;
            size_t cap, size = link.keyed ? RADA_TELEMETRY_TAGGED_SIZE : RADA_TELEMETRY_SIZE;
            uint32_t seq0 = link.tx_seq;
            int ok = rada_packet_decode(&link, NULL, 0, 0.0, &pk) == RADA_DROP_TRUNCATED;
            ok &= rada_packet_decode(&link, NULL, 100, 0.0, &pk) == RADA_DROP_TRUNCATED;
            memset(&t, 0, sizeof t);
            ok &= rada_telemetry_encode(&link, &t, 0.0, NULL, 1000) == 0;
            ok &= rada_telemetry_encode(&link, NULL, 0.0, buf2, BUF_MAX) == 0;
            ok &= rada_telemetry_encode(NULL, &t, 0.0, buf2, BUF_MAX) == 0;
            ok &= rada_packet_decode(NULL, buf2, 100, 0.0, &pk) == RADA_DROP_INTERNAL;
            for (cap = 0; cap < size; ++cap)
                ok &= rada_telemetry_encode(&link, &t, 0.0, buf2 + BUF_MAX - cap, cap) == 0;
            ok &= link.tx_seq == seq0;
            ok &= rada_telemetry_encode(&link, &t, 0.0, buf2 + BUF_MAX - size, size) == size;
            ok &= link.tx_seq == seq0 + 1u;
            printf("edges %s\n", ok ? "OK" : "FAIL");
        } else if (strcmp(tok[0], "parse") == 0 && nt == 4) {
            long n = parse_hex(tok[1], buf, sizeof buf);
            if (n < 0) { printf("error hex\n"); return 2; }
            printf("parse %d\n", rada_controller_parse(buf, (size_t)n, atoi(tok[2]),
                                                       strtoull(tok[3], NULL, 10), &ctl,
                                                       &scratch));
        } else if (strcmp(tok[0], "obinit") == 0 && nt == 4) {
            long n = parse_hex(tok[1], buf, sizeof buf);
            int r;
            if (n < 0) { printf("error hex\n"); return 2; }
            r = rada_controller_parse(buf, (size_t)n, 0, 0, &ctl, &scratch);
            if (r != 0) {
                printf("parse %d\n", r);
            } else {
                rada_onboard_init(&ob, &ctl, strtod(tok[2], NULL), strtod(tok[3], NULL));
                nq = 0;
                printf("ok\n");
            }
        } else if (strcmp(tok[0], "obchunk") == 0 && nt == 7 && nq < 64) {
            rada_update_chunk *u = &queue[nq].update;
            long n = parse_hex(tok[6], buf, sizeof buf);
            if (n < 0 || n > RADA_UPDATE_CHUNK) { printf("error hex\n"); return 2; }
            memset(&queue[nq], 0, sizeof queue[nq]);
            queue[nq].type = RADA_TYPE_UPDATE;
            u->update_id = strtoull(tok[1], NULL, 10);
            u->transfer = (uint32_t)strtoul(tok[2], NULL, 10);
            u->index = (uint16_t)atoi(tok[3]);
            u->count = (uint16_t)atoi(tok[4]);
            u->total = (uint32_t)strtoul(tok[5], NULL, 10);
            u->used = (uint16_t)n;
            memcpy(u->data, buf, (size_t)n);
            nq += 1;
            printf("ok\n");
        } else if (strcmp(tok[0], "obroll") == 0 && nt == 3 && nq < 64) {
            memset(&queue[nq], 0, sizeof queue[nq]);
            queue[nq].type = RADA_TYPE_ROLLBACK;
            queue[nq].rollback.from_id = strtoull(tok[1], NULL, 10);
            queue[nq].rollback.transfer = (uint32_t)strtoul(tok[2], NULL, 10);
            nq += 1;
            printf("ok\n");
        } else if (strcmp(tok[0], "obperiod") == 0 && nt == 13) {
            double r[5], y[5], U[5], m[8];
            rada_telemetry t;
            int i;
            for (i = 0; i < 5; ++i) {
                r[i] = strtod(tok[3 + i], NULL);
                y[i] = strtod(tok[8 + i], NULL);
            }
            rada_onboard_period(&ob, queue, nq, strtod(tok[1], NULL), atoi(tok[2]), r, y, U, m);
            nq = 0;
            memset(&t, 0, sizeof t);
            rada_onboard_fields(&ob, &t);
            printf("period");
            for (i = 0; i < 5; ++i) printf(" %.17g", U[i]);
            for (i = 0; i < 8; ++i) printf(" %.17g", m[i]);
            printf(" %u %llu %.17g %llu %lu %u %u %u\n", t.controller,
                   (unsigned long long)t.controller_id, t.swap_time,
                   (unsigned long long)t.update_id, (unsigned long)t.update_transfer,
                   t.update_state, t.update_reason, t.update_chunks);
        } else {
            printf("error unknown command %s\n", tok[0]);
            return 2;
        }
        fflush(stdout);
    }
    return 0;
}
