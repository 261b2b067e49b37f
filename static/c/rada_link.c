/* rada_link.c: see rada_link.h. C99, libc only, no allocation, no global mutable state. */
#include "rada_link.h"

#include <math.h>
#include <stdio.h>
#include <string.h>
#include <time.h>

/* The wire format needs IEEE 754 binary32/binary64 floats (their bits are copied). */
typedef char rada_needs_64_bit_double[(sizeof(double) == 8) ? 1 : -1];
typedef char rada_needs_32_bit_float[(sizeof(float) == 4) ? 1 : -1];

/* ------------------------------------------------------------------ little-endian bytes */
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

static uint32_t get32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static uint64_t get64(const uint8_t *p) {
    return (uint64_t)get32(p) | ((uint64_t)get32(p + 4) << 32);
}

static double getf64(const uint8_t *p) {
    uint64_t u = get64(p);
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

static void put16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v) {
    int i;
    for (i = 0; i < 4; ++i) p[i] = (uint8_t)(v >> (8 * i));
}

static void put64(uint8_t *p, uint64_t v) {
    int i;
    for (i = 0; i < 8; ++i) p[i] = (uint8_t)(v >> (8 * i));
}

static void putf64(uint8_t *p, double d) {
    uint64_t u;
    memcpy(&u, &d, sizeof u);
    put64(p, u);
}

static void putf32(uint8_t *p, float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    put32(p, u);
}

/* ------------------------------------------------------------------ SHA-256 (FIPS 180-4) */
static const uint32_t sha256_k[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
    0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
    0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
    0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
    0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
    0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
    0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
    0xc67178f2u};

static uint32_t rotr(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

static void sha256_block(uint32_t h[8], const uint8_t *p) {
    uint32_t w[64], a, b, c, d, e, f, g, hh, t1, t2;
    int i;
    for (i = 0; i < 16; ++i)
        w[i] = ((uint32_t)p[4 * i] << 24) | ((uint32_t)p[4 * i + 1] << 16) |
               ((uint32_t)p[4 * i + 2] << 8) | (uint32_t)p[4 * i + 3];
    for (i = 16; i < 64; ++i) {
        uint32_t s0 = rotr(w[i - 15], 7) ^ rotr(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = rotr(w[i - 2], 17) ^ rotr(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = h[0]; b = h[1]; c = h[2]; d = h[3]; e = h[4]; f = h[5]; g = h[6]; hh = h[7];
    for (i = 0; i < 64; ++i) {
        t1 = hh + (rotr(e, 6) ^ rotr(e, 11) ^ rotr(e, 25)) + ((e & f) ^ (~e & g)) + sha256_k[i] +
             w[i];
        t2 = (rotr(a, 2) ^ rotr(a, 13) ^ rotr(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
        hh = g; g = f; f = e; e = d + t1; d = c; c = b; b = a; a = t1 + t2;
    }
    h[0] += a; h[1] += b; h[2] += c; h[3] += d; h[4] += e; h[5] += f; h[6] += g; h[7] += hh;
}

void rada_sha256_init(rada_sha256_ctx *ctx) {
    static const uint32_t h0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(ctx->h, h0, sizeof h0);
    ctx->bytes = 0;
    ctx->used = 0;
}

void rada_sha256_update(rada_sha256_ctx *ctx, const void *data, size_t len) {
    const uint8_t *p = (const uint8_t *)data;
    ctx->bytes += len;
    while (len > 0) {
        size_t take = 64 - ctx->used;
        if (take > len) take = len;
        if (ctx->used == 0 && len >= 64) { /* a whole block straight from the input */
            sha256_block(ctx->h, p);
            p += 64;
            len -= 64;
            continue;
        }
        memcpy(ctx->block + ctx->used, p, take);
        ctx->used += take;
        p += take;
        len -= take;
        if (ctx->used == 64) {
            sha256_block(ctx->h, ctx->block);
            ctx->used = 0;
        }
    }
}

void rada_sha256_final(rada_sha256_ctx *ctx, uint8_t digest[32]) {
    uint64_t bits = ctx->bytes * 8u;
    int i;
    ctx->block[ctx->used++] = 0x80;
    if (ctx->used > 56) {
        memset(ctx->block + ctx->used, 0, 64 - ctx->used);
        sha256_block(ctx->h, ctx->block);
        ctx->used = 0;
    }
    memset(ctx->block + ctx->used, 0, 56 - ctx->used);
    for (i = 0; i < 8; ++i) ctx->block[56 + i] = (uint8_t)(bits >> (56 - 8 * i));
    sha256_block(ctx->h, ctx->block);
    for (i = 0; i < 8; ++i) {
        digest[4 * i] = (uint8_t)(ctx->h[i] >> 24);
        digest[4 * i + 1] = (uint8_t)(ctx->h[i] >> 16);
        digest[4 * i + 2] = (uint8_t)(ctx->h[i] >> 8);
        digest[4 * i + 3] = (uint8_t)ctx->h[i];
    }
}

void rada_sha256(const void *data, size_t len, uint8_t digest[32]) {
    rada_sha256_ctx ctx;
    rada_sha256_init(&ctx);
    rada_sha256_update(&ctx, data, len);
    rada_sha256_final(&ctx, digest);
}

/* ------------------------------------------------------------------ HMAC-SHA256 (RFC 2104) */
static void hmac_prepare(const uint8_t *key, size_t key_len, rada_sha256_ctx *inner,
                         rada_sha256_ctx *outer) {
    uint8_t k[64], pad[64];
    int i;
    memset(k, 0, sizeof k);
    if (key_len > 64)
        rada_sha256(key, key_len, k);
    else if (key_len > 0)
        memcpy(k, key, key_len);
    for (i = 0; i < 64; ++i) pad[i] = (uint8_t)(k[i] ^ 0x36);
    rada_sha256_init(inner);
    rada_sha256_update(inner, pad, 64);
    for (i = 0; i < 64; ++i) pad[i] = (uint8_t)(k[i] ^ 0x5c);
    rada_sha256_init(outer);
    rada_sha256_update(outer, pad, 64);
}

static void hmac_finish(const rada_sha256_ctx *inner, const rada_sha256_ctx *outer,
                        const void *msg, size_t len, uint8_t mac[32]) {
    rada_sha256_ctx c = *inner;
    uint8_t ih[32];
    rada_sha256_update(&c, msg, len);
    rada_sha256_final(&c, ih);
    c = *outer;
    rada_sha256_update(&c, ih, sizeof ih);
    rada_sha256_final(&c, mac);
}

void rada_hmac_sha256(const uint8_t *key, size_t key_len, const void *msg, size_t len,
                      uint8_t mac[32]) {
    rada_sha256_ctx inner, outer;
    hmac_prepare(key, key_len, &inner, &outer);
    hmac_finish(&inner, &outer, msg, len, mac);
}

/* ------------------------------------------------------------------ CRC32, SplitMix64 */
uint32_t rada_crc32(const uint8_t *buf, size_t len) {
    /* the reflected polynomial 0xEDB88320, four bits at a time */
    static const uint32_t t[16] = {
        0x00000000u, 0x1db71064u, 0x3b6e20c8u, 0x26d930acu, 0x76dc4190u, 0x6b6b51f4u,
        0x4db26158u, 0x5005713cu, 0xedb88320u, 0xf00f9344u, 0xd6d6a3e8u, 0xcb61b38cu,
        0x9b64c2b0u, 0x86d3d2d4u, 0xa00ae278u, 0xbdbdf21cu};
    uint32_t c = 0xFFFFFFFFu;
    size_t i;
    for (i = 0; i < len; ++i) {
        c ^= buf[i];
        c = (c >> 4) ^ t[c & 15u];
        c = (c >> 4) ^ t[c & 15u];
    }
    return c ^ 0xFFFFFFFFu;
}

uint64_t rada_splitmix64(uint64_t *state) {
    uint64_t z = (*state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static uint64_t draw_nonzero(rada_link *link) {
    uint64_t v;
    do v = rada_splitmix64(&link->rng);
    while (v == 0);
    return v;
}

/* ------------------------------------------------------------------ challenges */
static void new_challenge(rada_link *link, double now) {
    rada_challenge *c;
    if (link->ring_used > 0) link->ring_head = (link->ring_head + 1) % RADA_CHALLENGE_MEMORY;
    if (link->ring_used < RADA_CHALLENGE_MEMORY) link->ring_used += 1;
    c = &link->ring[link->ring_head];
    c->challenge = draw_nonzero(link);
    c->drawn_at = now;
    c->draw = ++link->draws;
    if (link->ring_used > 1) link->prev_challenge = link->my_challenge;
    link->my_challenge = c->challenge;
}

static void tick(rada_link *link, double now) {
    if (now - link->ring[link->ring_head].drawn_at >= RADA_CHALLENGE_PERIOD_S)
        new_challenge(link, now);
}

void rada_link_tick(rada_link *link, double now) {
    if (link != NULL) tick(link, now);
}

/* The remembered challenge equal to `echo`, newest first; NULL if none. */
static const rada_challenge *find_challenge(const rada_link *link, uint64_t echo) {
    uint32_t k, i = link->ring_head;
    for (k = 0; k < link->ring_used; ++k) {
        if (link->ring[i].challenge == echo) return &link->ring[i];
        i = i == 0 ? RADA_CHALLENGE_MEMORY - 1 : i - 1;
    }
    return NULL;
}

/* ------------------------------------------------------------------ init */
void rada_link_init_seeded(rada_link *link, const uint8_t *key, size_t key_len, uint64_t seed,
                           double now) {
    memset(link, 0, sizeof *link);
    link->keyed = key != NULL && key_len > 0;
    if (link->keyed) hmac_prepare(key, key_len, &link->hmac_inner, &link->hmac_outer);
    link->rng = seed;
    link->my_session = draw_nonzero(link);
    new_challenge(link, now);
    link->prev_challenge = link->my_challenge;
}

#ifndef RADA_LINK_ENTROPY_FILE
#define RADA_LINK_ENTROPY_FILE "/dev/urandom"
#endif

void rada_link_init(rada_link *link, const uint8_t *key, size_t key_len, double now) {
    uint8_t b[8];
    uint64_t seed = 0;
    int i, ok = 0;
    FILE *f = fopen(RADA_LINK_ENTROPY_FILE, "rb");
    if (f != NULL) {
        ok = fread(b, 1, sizeof b, f) == sizeof b;
        fclose(f);
    }
    if (ok) {
        for (i = 0; i < 8; ++i) seed |= (uint64_t)b[i] << (8 * i);
    } else { /* weak fallback, see rada_link.h */
        uint64_t s = (uint64_t)time(NULL);
        seed = rada_splitmix64(&s) ^ (uint64_t)clock();
        s = seed ^ (uint64_t)(uintptr_t)link;
        seed = rada_splitmix64(&s);
    }
    rada_link_init_seeded(link, key, key_len, seed, now);
    /* Keyed, the session binding needs ids a restart cannot repeat: without entropy they may
     * repeat at every boot, and a command recorded in an earlier boot would be fresh again. */
    link->unseeded = !ok && link->keyed;
}

/* ------------------------------------------------------------------ names, counters */
static const char *const drop_names[RADA_DROP_COUNT] = {
    "truncated", "oversized", "magic", "version", "type", "unexpected_type",
    "auth", "unauthenticated", "unexpected_tag", "bad_tag", "crc", "nonfinite",
    "range", "stale_session", "duplicate", "out_of_order", "internal", "stale"};

const char *rada_drop_name(int code) {
    if (code == RADA_ACCEPTED) return "accepted";
    if (code < 0 && code >= -RADA_DROP_COUNT) return drop_names[-code - 1];
    return "unknown";
}

uint32_t rada_link_dropped(const rada_link *link, int code) {
    if (code < 0 && code >= -RADA_DROP_COUNT) return link->dropped[-code - 1];
    return 0;
}

static int drop(rada_link *link, int code) {
    link->dropped[-code - 1] += 1;
    return code;
}

/* ------------------------------------------------------------------ packet decoding */
/* Header offsets (docs/telemetry.md). */
enum {
    OFF_VERSION = 4, OFF_TYPE = 6, OFF_AUTH = 7, OFF_SEQ = 8, OFF_TIMESTAMP = 12,
    OFF_SESSION = 20, OFF_CHALLENGE = 28, OFF_ECHO = 36,
    CMD_PSI = 44, CMD_XDOT = 52, CMD_YDOT = 60, CMD_STOP = 68, CMD_HEARTBEAT = 69,
    CMD_BODY = 73,
    UPD_ID = 44, UPD_TRANSFER = 52, UPD_INDEX = 56, UPD_COUNT = 58, UPD_TOTAL = 60,
    UPD_DATA = 64, UPD_BODY = 1088,
    RB_FROM = 44, RB_TRANSFER = 52, RB_BODY = 56,
    TEL_BODY = 259
};

/* The sequencer of app/link/stats.py with resync_after=None: 1 newer (accepted), else the
 * drop code. */
static int sequence(rada_link *link, uint32_t seq) {
    uint32_t d, back;
    if (!link->seq_started) {
        link->seq_started = 1;
        link->seq_newest = seq;
        link->seq_seen = 1;
        return 1;
    }
    d = (uint32_t)(seq - link->seq_newest); /* modulo 2**32 */
    if (d == 0) return RADA_DROP_DUPLICATE;
    if (d < 0x80000000u) {
        link->seq_seen = d < RADA_SEQ_WINDOW ? (link->seq_seen << d) | 1u : 1u;
        link->seq_newest = seq;
        return 1;
    }
    back = (uint32_t)(0u - d);
    if (back < RADA_SEQ_WINDOW) {
        uint64_t bit = (uint64_t)1 << back;
        if (link->seq_seen & bit) return RADA_DROP_DUPLICATE;
        link->seq_seen |= bit;
        return RADA_DROP_OUT_OF_ORDER;
    }
    return RADA_DROP_OUT_OF_ORDER;
}

static int tag_ok(const rada_link *link, const uint8_t *buf, size_t body) {
    uint8_t mac[32];
    unsigned diff = 0;
    int i;
    hmac_finish(&link->hmac_inner, &link->hmac_outer, buf, body, mac);
    for (i = 0; i < RADA_TAG_SIZE; ++i) diff |= (unsigned)(mac[i] ^ buf[body + (size_t)i]);
    return diff == 0;
}

/* The value checks of one type's payload (nonfinite, range); 0 if they pass. */
static int check_payload(unsigned type, const uint8_t *buf) {
    if (type == RADA_TYPE_COMMAND) {
        double psi = getf64(buf + CMD_PSI), xd = getf64(buf + CMD_XDOT),
               yd = getf64(buf + CMD_YDOT);
        if (!isfinite(getf64(buf + OFF_TIMESTAMP)) || !isfinite(psi) || !isfinite(xd) ||
            !isfinite(yd))
            return RADA_DROP_NONFINITE;
        if (fabs(psi) > RADA_ANGLE_LIMIT || buf[CMD_STOP] > 1) return RADA_DROP_RANGE;
        return 0;
    }
    if (!isfinite(getf64(buf + OFF_TIMESTAMP))) return RADA_DROP_NONFINITE;
    if (type == RADA_TYPE_UPDATE) {
        uint32_t index = get16(buf + UPD_INDEX), count = get16(buf + UPD_COUNT);
        uint32_t total = get32(buf + UPD_TOTAL), used, i;
        if (get64(buf + UPD_ID) == 0 || get32(buf + UPD_TRANSFER) == 0) return RADA_DROP_RANGE;
        if (count < 1 || count > RADA_UPDATE_MAX_CHUNKS || index >= count) return RADA_DROP_RANGE;
        if (total < 1 || total > RADA_UPDATE_MAX_BYTES ||
            count != (total + RADA_UPDATE_CHUNK - 1) / RADA_UPDATE_CHUNK)
            return RADA_DROP_RANGE;
        used = total - index * RADA_UPDATE_CHUNK;
        if (used > RADA_UPDATE_CHUNK) used = RADA_UPDATE_CHUNK;
        for (i = used; i < RADA_UPDATE_CHUNK; ++i)
            if (buf[UPD_DATA + i] != 0) return RADA_DROP_RANGE;
        return 0;
    }
    /* rollback */
    if (get32(buf + RB_TRANSFER) == 0) return RADA_DROP_RANGE;
    return 0;
}

int rada_packet_decode(rada_link *link, const uint8_t *buf, size_t len, double now,
                       rada_packet *out) {
    unsigned type, auth;
    size_t size, body;
    uint64_t session, challenge, echo;
    uint32_t seq;
    double drawn_at = now;
    int r;
    if (link == NULL) return RADA_DROP_INTERNAL; /* a caller bug: nothing to count it in */
    if (len < RADA_HEADER_SIZE || buf == NULL) return drop(link, RADA_DROP_TRUNCATED);
    if (memcmp(buf, "RADA", 4) != 0) return drop(link, RADA_DROP_MAGIC);
    if (get16(buf + OFF_VERSION) != RADA_PROTOCOL_VERSION) return drop(link, RADA_DROP_VERSION);
    type = buf[OFF_TYPE];
    if (type < RADA_TYPE_TELEMETRY || type > RADA_TYPE_ROLLBACK)
        return drop(link, RADA_DROP_TYPE);
    if (type == RADA_TYPE_TELEMETRY) return drop(link, RADA_DROP_UNEXPECTED_TYPE);
    auth = buf[OFF_AUTH];
    if (auth != RADA_AUTH_CRC && auth != RADA_AUTH_TAG) return drop(link, RADA_DROP_AUTH);
    body = type == RADA_TYPE_COMMAND ? CMD_BODY : type == RADA_TYPE_UPDATE ? UPD_BODY : RB_BODY;
    size = body + (auth == RADA_AUTH_TAG ? RADA_TAG_SIZE : 4);
    if (len < size) return drop(link, RADA_DROP_TRUNCATED);
    if (len > size) return drop(link, RADA_DROP_OVERSIZED);
    if (link->keyed) {
        if (link->unseeded) return drop(link, RADA_DROP_INTERNAL); /* see rada_link_init */
        if (auth == RADA_AUTH_CRC) return drop(link, RADA_DROP_UNAUTHENTICATED);
        if (!tag_ok(link, buf, body)) return drop(link, RADA_DROP_BAD_TAG);
    } else {
        if (auth == RADA_AUTH_TAG) return drop(link, RADA_DROP_UNEXPECTED_TAG);
        if (rada_crc32(buf, body) != get32(buf + body)) return drop(link, RADA_DROP_CRC);
    }
    r = check_payload(type, buf);
    if (r < 0) return drop(link, r);

    session = get64(buf + OFF_SESSION);
    challenge = get64(buf + OFF_CHALLENGE);
    echo = get64(buf + OFF_ECHO);
    seq = get32(buf + OFF_SEQ);
    if (session == 0 || challenge == 0) return drop(link, RADA_DROP_RANGE);
    tick(link, now);
    if (link->has_peer && session == link->peer_session) {
        if (link->keyed) {
            const rada_challenge *c = find_challenge(link, echo);
            if (c == NULL || now - c->drawn_at > RADA_AGE_BOUND_S) {
                uint32_t d = (uint32_t)(seq - link->peer_newest);
                if (d != 0 && d < 0x80000000u) { /* the peer's newest: answer its challenge */
                    link->peer_challenge = challenge;
                    link->peer_newest = seq;
                }
                return drop(link, c == NULL ? RADA_DROP_STALE_SESSION : RADA_DROP_STALE);
            }
            drawn_at = c->drawn_at;
        }
        r = sequence(link, seq);
        if (r < 0) return drop(link, r);
    } else {
        if (link->keyed) {
            const rada_challenge *c = find_challenge(link, echo);
            if (c == NULL || c->draw < link->min_new_session_draw) {
                if (!link->has_peer) link->peer_challenge = challenge; /* bootstrap */
                return drop(link, RADA_DROP_STALE_SESSION);
            }
            if (now - c->drawn_at > RADA_AGE_BOUND_S) {
                if (!link->has_peer) link->peer_challenge = challenge;
                return drop(link, RADA_DROP_STALE);
            }
            drawn_at = c->drawn_at;
        }
        /* a new peer session: fresh sequencer, a new challenge of ours */
        link->has_peer = 1;
        link->peer_session = session;
        link->seq_started = 0;
        (void)sequence(link, seq);
        new_challenge(link, now);
        link->min_new_session_draw = link->draws;
    }
    link->peer_challenge = challenge;
    link->peer_newest = seq;
    link->accepted += 1;
    if (out != NULL) {
        out->type = (int)type;
        out->seq = seq;
        out->timestamp = getf64(buf + OFF_TIMESTAMP);
        if (type == RADA_TYPE_COMMAND) {
            out->command.psi_ref = getf64(buf + CMD_PSI);
            out->command.xdot_ref = getf64(buf + CMD_XDOT);
            out->command.ydot_ref = getf64(buf + CMD_YDOT);
            out->command.stop = buf[CMD_STOP];
            out->command.heartbeat = get32(buf + CMD_HEARTBEAT);
            out->command.seq = seq;
            out->command.timestamp = out->timestamp;
            out->command.drawn_at = drawn_at;
        } else if (type == RADA_TYPE_UPDATE) {
            rada_update_chunk *u = &out->update;
            u->update_id = get64(buf + UPD_ID);
            u->transfer = get32(buf + UPD_TRANSFER);
            u->index = get16(buf + UPD_INDEX);
            u->count = get16(buf + UPD_COUNT);
            u->total = get32(buf + UPD_TOTAL);
            u->used = (uint16_t)(u->total - (uint32_t)u->index * RADA_UPDATE_CHUNK >
                                         RADA_UPDATE_CHUNK
                                     ? RADA_UPDATE_CHUNK
                                     : u->total - (uint32_t)u->index * RADA_UPDATE_CHUNK);
            memcpy(u->data, buf + UPD_DATA, RADA_UPDATE_CHUNK);
        } else {
            out->rollback.from_id = get64(buf + RB_FROM);
            out->rollback.transfer = get32(buf + RB_TRANSFER);
        }
    }
    return RADA_ACCEPTED;
}

/* ------------------------------------------------------------------ telemetry encoding */
size_t rada_telemetry_encode(rada_link *link, const rada_telemetry *t, double now, uint8_t *buf,
                             size_t cap) {
    size_t size;
    uint8_t *p;
    int i;
    if (link == NULL || t == NULL) return 0;
    size = link->keyed ? RADA_TELEMETRY_TAGGED_SIZE : RADA_TELEMETRY_SIZE;
    if (buf == NULL || cap < size) return 0;
    tick(link, now);
    memcpy(buf, "RADA", 4);
    put16(buf + OFF_VERSION, RADA_PROTOCOL_VERSION);
    buf[OFF_TYPE] = RADA_TYPE_TELEMETRY;
    buf[OFF_AUTH] = link->keyed ? RADA_AUTH_TAG : RADA_AUTH_CRC;
    put32(buf + OFF_SEQ, link->tx_seq);
    putf64(buf + OFF_TIMESTAMP, t->timestamp);
    put64(buf + OFF_SESSION, link->my_session);
    put64(buf + OFF_CHALLENGE, link->my_challenge);
    put64(buf + OFF_ECHO, link->peer_challenge);
    p = buf + RADA_HEADER_SIZE;
    for (i = 0; i < 5; ++i, p += 8) putf64(p, t->y[i]);
    for (i = 0; i < 2; ++i, p += 8) putf64(p, t->positions[i]);
    for (i = 0; i < 5; ++i, p += 8) putf64(p, t->U[i]);
    for (i = 0; i < 8; ++i, p += 4) putf32(p, t->motors[i]);
    for (i = 0; i < 5; ++i, p += 8) putf64(p, t->refs[i]);
    for (i = 0; i < 2; ++i, p += 4) putf32(p, t->batteries[i]);
    *p++ = t->controller;
    put16(p, t->flags);
    p += 2;
    put32(p, t->last_command_seq);
    p += 4;
    put64(p, t->controller_id);
    p += 8;
    putf64(p, t->swap_time);
    p += 8;
    put64(p, t->update_id);
    p += 8;
    put32(p, t->update_transfer);
    p += 4;
    *p++ = t->update_state;
    *p++ = t->update_reason;
    put16(p, t->update_chunks);
    p += 2;
    if ((size_t)(p - buf) != TEL_BODY) return 0; /* layout drift: cannot happen */
    if (link->keyed) {
        uint8_t mac[32];
        hmac_finish(&link->hmac_inner, &link->hmac_outer, buf, TEL_BODY, mac);
        memcpy(p, mac, RADA_TAG_SIZE);
    } else {
        put32(p, rada_crc32(buf, TEL_BODY));
    }
    link->tx_seq += 1;
    return size;
}

/* ------------------------------------------------------------------ heartbeat rule */
int rada_commanded_refs(const rada_command *cmd, double received_at, double now, double timeout,
                        double hold, double refs[3]) {
    refs[0] = refs[1] = refs[2] = 0.0;
    if (cmd == NULL || now - received_at > timeout || now - cmd->drawn_at > hold) return 1;
    if (!cmd->stop) {
        refs[0] = cmd->psi_ref;
        refs[1] = cmd->xdot_ref;
        refs[2] = cmd->ydot_ref;
    }
    return 0;
}
