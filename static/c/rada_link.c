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

/* ------------------------------------------------------------------ controllers */
/* The blob's header (controllers/onboard.py): magic, format, kind, mixing, code,
 * discretisation, anti-windup, n, n_in, n_out, Ts, u_nom, sign_offset. */
enum { BLOB_HEADER = 40, BLOB_FORMAT = 1 };
#define RADA_BOUND_AB 1e4
#define RADA_BOUND_CD 1e9
#define RADA_BOUND_U_NOM 30000.0
#define RADA_BOUND_OFFSET 65535.0
#define RADA_BOUND_GAIN 1e7
#define RADA_BOUND_N 1e4
#define RADA_BOUND_LIMIT 65535.0
#define RADA_TS_TOLERANCE 1e-12
#define RADA_INTEGRATOR_TOLERANCE 1e-9
#define RADA_SINGULAR_PIVOT 1e-9
#define RADA_STABILITY_SQUARINGS 10

static const double disc_c[3] = {0.0, 1.0, 0.5}; /* forward Euler, backward Euler, Tustin */

uint64_t rada_update_id(const uint8_t *buf, size_t len) {
    uint8_t d[32];
    uint64_t id = 0;
    int i;
    rada_sha256(buf, len, d);
    for (i = 0; i < 8; ++i) id = (id << 8) | d[i];
    return id;
}

static size_t blob_length(int kind, int n) {
    size_t un = (size_t)n, roles = un + ((8u - un % 8u) % 8u);
    if (kind == RADA_KIND_PID) return BLOB_HEADER + 8u * 25u;
    return BLOB_HEADER + roles + 8u * (un * un + un * 10u + 5u * un + 50u);
}

static int all_finite(const double *v, size_t n) {
    size_t i;
    for (i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

static int abs_within(const double *v, size_t n, double bound) {
    size_t i;
    for (i = 0; i < n; ++i)
        if (fabs(v[i]) > bound) return 0;
    return 1;
}

static void read_f64s(const uint8_t *p, double *out, size_t n) {
    size_t i;
    for (i = 0; i < n; ++i) out[i] = getf64(p + 8u * i);
}

/* Gaussian elimination with partial pivoting on the k x k matrix m (row-major, stride k,
 * overwritten): 1 if a pivot is below RADA_SINGULAR_PIVOT times the largest |entry|. */
static int pivots_singular(double *m, int k) {
    double scale = 0.0;
    int i, j, r;
    for (i = 0; i < k * k; ++i)
        if (fabs(m[i]) > scale) scale = fabs(m[i]);
    if (!(scale > 0.0)) return 1;
    for (j = 0; j < k; ++j) {
        int p = j;
        for (i = j + 1; i < k; ++i)
            if (fabs(m[i * k + j]) > fabs(m[p * k + j])) p = i;
        if (fabs(m[p * k + j]) <= RADA_SINGULAR_PIVOT * scale) return 1;
        if (p != j)
            for (r = 0; r < k; ++r) {
                double t = m[j * k + r];
                m[j * k + r] = m[p * k + r];
                m[p * k + r] = t;
            }
        for (i = j + 1; i < k; ++i) {
            double f = m[i * k + j] / m[j * k + j];
            for (r = 0; r < k; ++r) m[i * k + r] -= f * m[j * k + r];
        }
    }
    return 0;
}

/* Solve the k x k system m z = b (m overwritten, partial pivoting); z into b. */
static void solve(double *m, double *b, int k) {
    int i, j, r;
    for (j = 0; j < k; ++j) {
        int p = j;
        for (i = j + 1; i < k; ++i)
            if (fabs(m[i * k + j]) > fabs(m[p * k + j])) p = i;
        if (p != j) {
            double t;
            for (r = 0; r < k; ++r) {
                t = m[j * k + r];
                m[j * k + r] = m[p * k + r];
                m[p * k + r] = t;
            }
            t = b[j];
            b[j] = b[p];
            b[p] = t;
        }
        for (i = j + 1; i < k; ++i) {
            double f = m[i * k + j] / m[j * k + j];
            for (r = j; r < k; ++r) m[i * k + r] -= f * m[j * k + r];
            b[i] -= f * b[j];
        }
    }
    for (i = k - 1; i >= 0; --i) {
        double acc = b[i];
        for (r = i + 1; r < k; ++r) acc -= m[i * k + r] * b[r];
        b[i] = acc / m[i * k + i];
    }
}

/* ||M^(2^squarings)||_inf < 1 for the k x k matrix in s->m[0] (controllers/onboard.py
 * power_norm_below_one); a power that overflows is not below one. */
static int power_norm_below_one(rada_scratch *s, int k) {
    int q, i, j, l, cur = 0;
    double worst = 0.0;
    for (q = 0; q < RADA_STABILITY_SQUARINGS; ++q) {
        const double *a = s->m[cur];
        double *o = s->m[1 - cur];
        for (i = 0; i < k; ++i)
            for (j = 0; j < k; ++j) {
                double acc = 0.0;
                for (l = 0; l < k; ++l) acc += a[i * k + l] * a[l * k + j];
                o[i * k + j] = acc;
            }
        cur = 1 - cur;
        if (!all_finite(s->m[cur], (size_t)(k * k))) return 0;
    }
    for (i = 0; i < k; ++i) {
        double row = 0.0;
        for (j = 0; j < k; ++j) row += fabs(s->m[cur][i * k + j]);
        if (row > worst) worst = row;
    }
    return worst < 1.0;
}

static int parse_pid(const uint8_t *buf, rada_controller *c) {
    double flat[20];
    int j;
    read_f64s(buf + BLOB_HEADER, flat, 20);
    read_f64s(buf + BLOB_HEADER + 160, c->limits, 5);
    for (j = 0; j < 20; ++j) c->gains[j / 4][j % 4] = flat[j];
    if (!isfinite(c->u_nom) || !isfinite(c->sign_offset) || !all_finite(flat, 20) ||
        !all_finite(c->limits, 5))
        return RADA_REASON_NONFINITE;
    if (c->u_nom < 0.0 || c->u_nom > RADA_BOUND_U_NOM || c->sign_offset < 0.0 ||
        c->sign_offset > RADA_BOUND_OFFSET)
        return RADA_REASON_BOUNDS;
    for (j = 0; j < 5; ++j) {
        int k;
        for (k = 0; k < 3; ++k)
            if (c->gains[j][k] < 0.0 || c->gains[j][k] > RADA_BOUND_GAIN)
                return RADA_REASON_BOUNDS;
        if (c->gains[j][3] < 0.0 || c->gains[j][3] > RADA_BOUND_N) return RADA_REASON_BOUNDS;
        if (c->limits[j] <= 0.0 || c->limits[j] > RADA_BOUND_LIMIT) return RADA_REASON_BOUNDS;
    }
    for (j = 0; j < 5; ++j) {
        double D = c->gains[j][2], N = c->gains[j][3];
        double Tk = c->Ts * N / (1.0 + disc_c[c->discretization] * N * c->Ts);
        if (D > 0.0 && !(N > 0.0)) return RADA_REASON_FORM;
        if (!(Tk < 2.0)) return RADA_REASON_UNSTABLE;
    }
    return 0;
}

static int is_integrator(int r) {
    return r >= RADA_ROLE_INTEGRATOR && r < RADA_ROLE_INTEGRATOR + 5;
}

static int is_held(int r) { return r >= RADA_ROLE_HELD && r < RADA_ROLE_HELD + 5; }

/* The state whose value state i takes each period (its row of A a unit row on another state of
 * its own role, its row of B zero, within the tolerance), or -1 (controllers/onboard.py
 * _copied). */
static int copied(const rada_controller *c, int i) {
    int n = c->n, k = -1, l;
    for (l = 0; l < n && k < 0; ++l)
        if (fabs(c->A[i * n + l] - 1.0) <= RADA_INTEGRATOR_TOLERANCE) k = l;
    if (k < 0 || k == i || c->roles[k] != c->roles[i]) return -1;
    for (l = 0; l < n; ++l)
        if (l != k && fabs(c->A[i * n + l]) > RADA_INTEGRATOR_TOLERANCE) return -1;
    for (l = 0; l < 10; ++l)
        if (fabs(c->B[i * 10 + l]) > RADA_INTEGRATOR_TOLERANCE) return -1;
    return k;
}

/* The delay lines (controllers/onboard.py delay_lines): for each input j with held states, one
 * newest state (not a copy), every other a copy, the copies a single chain from the newest
 * through all of them, U_j the oldest (C's row j its unit row, D's row j zero). Fills
 * c->newest; 0 or RADA_REASON_FORM. */
static int find_delay_lines(rada_controller *c) {
    int n = c->n, i, j, l, src[RADA_MAX_STATES];
    for (i = 0; i < n; ++i) src[i] = is_held(c->roles[i]) ? copied(c, i) : -1;
    for (j = 0; j < 5; ++j) {
        int held = 0, newest = -1, fresh = 0, cur, len = 1;
        c->newest[j] = -1;
        for (i = 0; i < n; ++i) {
            if (c->roles[i] != RADA_ROLE_HELD + j) continue;
            held += 1;
            if (src[i] < 0) {
                fresh += 1;
                newest = i;
            }
        }
        if (held == 0) continue;
        if (fresh != 1) return RADA_REASON_FORM;
        cur = newest;
        while (len < held) {
            int next = -1, copies = 0;
            for (i = 0; i < n; ++i)
                if (c->roles[i] == RADA_ROLE_HELD + j && src[i] == cur) {
                    copies += 1;
                    next = i;
                }
            if (copies != 1) return RADA_REASON_FORM;
            cur = next;
            len += 1;
        }
        for (l = 0; l < n; ++l)
            if (fabs(c->C[j * n + l] - (l == cur ? 1.0 : 0.0)) > RADA_INTEGRATOR_TOLERANCE)
                return RADA_REASON_FORM;
        for (l = 0; l < 10; ++l)
            if (fabs(c->D[j * 10 + l]) > RADA_INTEGRATOR_TOLERANCE) return RADA_REASON_FORM;
        c->newest[j] = newest;
    }
    return 0;
}

static int parse_state_space(const uint8_t *buf, rada_controller *c, rada_scratch *s) {
    int n = c->n, i, j, seen[5] = {0, 0, 0, 0, 0}, integ[RADA_MAX_STATES], ni = 0;
    int rest[RADA_MAX_STATES], nr = 0;
    size_t off = BLOB_HEADER + (size_t)n + (size_t)((8 - n % 8) % 8);
    for (i = 0; i < n; ++i) c->roles[i] = buf[BLOB_HEADER + i];
    for (i = BLOB_HEADER + n; i < (int)off; ++i)
        if (buf[i] != 0) return RADA_REASON_FORMAT;
    for (i = 0; i < n; ++i) {
        int r = c->roles[i];
        if (!(r < 8 || is_integrator(r) || is_held(r) || r == RADA_ROLE_OTHER))
            return RADA_REASON_FORMAT;
    }
    read_f64s(buf + off, c->A, (size_t)(n * n));
    off += 8u * (size_t)(n * n);
    read_f64s(buf + off, c->B, (size_t)(n * 10));
    off += 8u * (size_t)(n * 10);
    read_f64s(buf + off, c->C, (size_t)(5 * n));
    off += 8u * (size_t)(5 * n);
    read_f64s(buf + off, c->D, 50);
    if (!isfinite(c->u_nom) || !isfinite(c->sign_offset) || !all_finite(c->A, (size_t)(n * n)) ||
        !all_finite(c->B, (size_t)(n * 10)) || !all_finite(c->C, (size_t)(5 * n)) ||
        !all_finite(c->D, 50))
        return RADA_REASON_NONFINITE;
    if (c->u_nom < 0.0 || c->u_nom > RADA_BOUND_U_NOM || c->sign_offset < 0.0 ||
        c->sign_offset > RADA_BOUND_OFFSET)
        return RADA_REASON_BOUNDS;
    for (i = 0; i < n; ++i) { /* a held state's rows compute a command: C's bound */
        double bound = is_held(c->roles[i]) ? RADA_BOUND_CD : RADA_BOUND_AB;
        if (!abs_within(c->A + i * n, (size_t)n, bound) || !abs_within(c->B + i * 10, 10, bound))
            return RADA_REASON_BOUNDS;
    }
    if (!abs_within(c->C, (size_t)(5 * n), RADA_BOUND_CD) || !abs_within(c->D, 50, RADA_BOUND_CD))
        return RADA_REASON_BOUNDS;
    for (i = 0; i < n; ++i) {
        int r = c->roles[i];
        if (is_integrator(r)) {
            seen[r - RADA_ROLE_INTEGRATOR] += 1;
            integ[ni++] = i;
        } else {
            rest[nr++] = i;
        }
    }
    for (j = 0; j < 5; ++j)
        if (seen[j] != 1) return RADA_REASON_FORM;
    for (i = 0; i < ni; ++i) {
        int row = integ[i], out = c->roles[row] - RADA_ROLE_INTEGRATOR;
        for (j = 0; j < n; ++j)
            if (fabs(c->A[row * n + j] - (j == row ? 1.0 : 0.0)) > RADA_INTEGRATOR_TOLERANCE)
                return RADA_REASON_FORM;
        for (j = 0; j < 10; ++j) {
            double want = j == out ? c->Ts : j == 5 + out ? -c->Ts : 0.0;
            if (fabs(c->B[row * 10 + j] - want) > RADA_INTEGRATOR_TOLERANCE * c->Ts)
                return RADA_REASON_FORM;
        }
    }
    if (find_delay_lines(c) != 0) return RADA_REASON_FORM;
    /* the bumpless start's solve, 5 x 5, columns the integrators in state order: C's row i, or
     * the row of A of input i's delay line's newest state */
    for (i = 0; i < 5; ++i)
        for (j = 0; j < 5; ++j)
            s->m[0][i * 5 + j] = c->newest[i] >= 0 ? c->A[c->newest[i] * n + integ[j]]
                                                   : c->C[i * n + integ[j]];
    if (pivots_singular(s->m[0], 5)) return RADA_REASON_FORM;
    if (nr > 0) {
        for (i = 0; i < nr; ++i)
            for (j = 0; j < nr; ++j) s->m[0][i * nr + j] = c->A[rest[i] * n + rest[j]];
        if (!power_norm_below_one(s, nr)) return RADA_REASON_UNSTABLE;
    }
    return 0;
}

int rada_controller_parse(const uint8_t *buf, size_t len, int check_id, uint64_t id,
                          rada_controller *out, rada_scratch *scratch) {
    int kind, mixing, code, disc, aw, n, n_in, n_out;
    if (buf == NULL || out == NULL || scratch == NULL) return RADA_REASON_FORMAT;
    if (check_id && rada_update_id(buf, len) != id) return RADA_REASON_ID;
    if (len < BLOB_HEADER) return RADA_REASON_FORMAT;
    if (memcmp(buf, "RCTL", 4) != 0 || buf[4] != BLOB_FORMAT) return RADA_REASON_FORMAT;
    kind = buf[5];
    mixing = buf[6];
    code = buf[7];
    disc = buf[8];
    aw = buf[9];
    if ((kind != RADA_KIND_STATE_SPACE && kind != RADA_KIND_PID) || mixing > 1 || code < 1 ||
        code > 5 || code == 4) /* 1 pid, 2 lqg, 3 lqg-split, 5 lqg-preview (controllers.registry) */
        return RADA_REASON_FORMAT;
    if ((code == 1) != (kind == RADA_KIND_PID)) return RADA_REASON_FORMAT;
    if (disc > 2 || aw > 1 || (kind == RADA_KIND_STATE_SPACE && (disc || aw)))
        return RADA_REASON_FORMAT;
    n = get16(buf + 10);
    n_in = get16(buf + 12);
    n_out = get16(buf + 14);
    if (n_in != RADA_N_INPUTS || n_out != RADA_N_OUTPUTS) return RADA_REASON_SIZE;
    if (kind == RADA_KIND_PID && n != 10) return RADA_REASON_SIZE;
    if (kind == RADA_KIND_STATE_SPACE && (n < 1 || n > RADA_MAX_STATES)) return RADA_REASON_SIZE;
    if (len != blob_length(kind, n)) return RADA_REASON_FORMAT;
    memset(out, 0, sizeof *out);
    out->kind = kind;
    out->code = code;
    out->mixing = mixing;
    out->discretization = disc;
    out->anti_windup = aw;
    out->n = n;
    out->Ts = getf64(buf + 16);
    out->u_nom = getf64(buf + 24);
    out->sign_offset = getf64(buf + 32);
    if (!isfinite(out->Ts) || fabs(out->Ts - RADA_CONTROL_PERIOD_S) > RADA_TS_TOLERANCE)
        return RADA_REASON_PERIOD;
    return kind == RADA_KIND_PID ? parse_pid(buf, out) : parse_state_space(buf, out, scratch);
}

static double sgn(double v) { return v > 0.0 ? 1.0 : v < 0.0 ? -1.0 : 0.0; }

/* The PID set's loop errors: angles directly, velocities in the robot frame (measured yaw). */
static void pid_errors(const double r[5], const double y[5], double e[5]) {
    double c = cos(y[2]), s = sin(y[2]), ex = r[3] - y[3], ey = r[4] - y[4];
    e[0] = r[0] - y[0];
    e[1] = r[1] - y[1];
    e[2] = r[2] - y[2];
    e[3] = c * ex + s * ey;
    e[4] = -s * ex + c * ey;
}

void rada_controller_step(const rada_controller *c, double x[RADA_MAX_STATES],
                          const double refs[5], const double y[5], double U[5]) {
    int i, j;
    if (c->kind == RADA_KIND_PID) {
        double e[5], T = c->Ts, cc = disc_c[c->discretization];
        pid_errors(refs, y, e);
        for (j = 0; j < 5; ++j) {
            double P = c->gains[j][0], I = c->gains[j][1], D = c->gains[j][2], N = c->gains[j][3];
            double xi = x[2 * j], f = x[2 * j + 1];
            double d = N * (D * e[j] - f) / (1.0 + cc * N * T);
            double u = P * e[j] + xi + cc * I * T * e[j] + d;
            double xi_next = xi + I * T * e[j];
            if (c->anti_windup == 1 && fabs(u) > c->limits[j] && sgn(e[j]) == sgn(u))
                xi_next = xi;
            x[2 * j] = xi_next;
            x[2 * j + 1] = f + T * d;
            U[j] = u;
        }
        return;
    }
    {
        double v[10], xn[RADA_MAX_STATES];
        int n = c->n;
        for (i = 0; i < 5; ++i) {
            v[i] = refs[i];
            v[5 + i] = y[i];
        }
        for (i = 0; i < 5; ++i) {
            double acc = 0.0;
            for (j = 0; j < n; ++j) acc += c->C[i * n + j] * x[j];
            for (j = 0; j < 10; ++j) acc += c->D[i * 10 + j] * v[j];
            U[i] = acc;
        }
        for (i = 0; i < n; ++i) {
            double acc = 0.0;
            for (j = 0; j < n; ++j) acc += c->A[i * n + j] * x[j];
            for (j = 0; j < 10; ++j) acc += c->B[i * 10 + j] * v[j];
            xn[i] = acc;
        }
        for (i = 0; i < n; ++i) x[i] = xn[i];
    }
}

void rada_controller_bumpless(const rada_controller *c, const double x_hat[8],
                              const double u_now[5], const double refs[5], const double y[5],
                              double x[RADA_MAX_STATES]) {
    int i, j, n = c->n, integ[5], ni = 0;
    double m[25], rhs[5], v[10];
    if (c->kind == RADA_KIND_PID) {
        double e[5], cc = disc_c[c->discretization];
        pid_errors(refs, y, e);
        for (j = 0; j < 5; ++j) {
            x[2 * j + 1] = c->gains[j][2] * e[j];
            x[2 * j] = u_now[j] - c->gains[j][0] * e[j] - cc * c->gains[j][1] * c->Ts * e[j];
        }
        return;
    }
    for (i = 0; i < n; ++i) {
        int r = c->roles[i];
        x[i] = r < 8 ? x_hat[r] : is_held(r) ? u_now[r - RADA_ROLE_HELD] : 0.0;
        if (is_integrator(r) && ni < 5) integ[ni++] = i;
    }
    for (i = 0; i < 5; ++i) {
        v[i] = refs[i];
        v[5 + i] = y[i];
    }
    for (i = 0; i < 5; ++i) {
        double acc = u_now[i];
        for (j = 0; j < n; ++j) acc -= c->C[i * n + j] * x[j];
        for (j = 0; j < 10; ++j) acc -= c->D[i * 10 + j] * v[j];
        rhs[i] = acc;
        for (j = 0; j < 5; ++j) m[i * 5 + j] = c->C[i * n + integ[j]];
    }
    for (i = 0; i < 5; ++i) { /* a delay line: the command entering it is u_now[i] */
        int h = c->newest[i];
        double acc = u_now[i];
        if (h < 0) continue;
        for (j = 0; j < n; ++j) acc -= c->A[h * n + j] * x[j];
        for (j = 0; j < 10; ++j) acc -= c->B[h * 10 + j] * v[j];
        rhs[i] = acc;
        for (j = 0; j < 5; ++j) m[i * 5 + j] = c->A[h * n + integ[j]];
    }
    solve(m, rhs, 5);
    for (j = 0; j < 5; ++j) x[integ[j]] = rhs[j];
}

void rada_controller_mix(const rada_controller *c, const double U[5], const double y[5],
                         const double refs[5], double motors[8]) {
    double psi = c->mixing == RADA_MIXING_YAW ? y[2] : 0.0, cs = cos(psi), sn = sin(psi);
    double ux = U[3] + c->sign_offset * sgn(refs[3]), uy = U[4] + c->sign_offset * sgn(refs[4]);
    motors[0] = c->u_nom + U[1];
    motors[1] = c->u_nom - U[0];
    motors[2] = c->u_nom - U[1];
    motors[3] = c->u_nom + U[0];
    motors[4] = -U[2] - cs * ux - sn * uy;
    motors[5] = -U[2] - sn * ux + cs * uy;
    motors[6] = -U[2] + cs * ux + sn * uy;
    motors[7] = -U[2] + sn * ux - cs * uy;
}

/* controllers/mixing.py continue_command: the U for `to` that gives the wheels what U gives
 * them through `from` at yaw psi. */
static void continue_command(const double U[5], const rada_controller *from,
                             const rada_controller *to, double psi, const double refs[5],
                             double out[5]) {
    double sx = sgn(refs[3]), sy = sgn(refs[4]), c = cos(psi), s = sin(psi);
    double x = U[3] + from->sign_offset * sx, y = U[4] + from->sign_offset * sy, t;
    int i;
    for (i = 0; i < 5; ++i) out[i] = U[i];
    if (from->mixing == RADA_MIXING_YAW) { /* earth frame -> robot frame */
        t = c * x + s * y;
        y = -s * x + c * y;
        x = t;
    }
    if (to->mixing == RADA_MIXING_YAW) { /* robot frame -> earth frame */
        t = c * x - s * y;
        y = s * x + c * y;
        x = t;
    }
    out[3] = x - to->sign_offset * sx;
    out[4] = y - to->sign_offset * sy;
}

/* ------------------------------------------------------------------ the robot's controllers */
void rada_onboard_init(rada_onboard *o, const rada_controller *builtin, double watchdog_deg,
                       double watchdog_s) {
    memset(o, 0, sizeof *o);
    o->slot[0] = *builtin;
    o->watchdog_rad = watchdog_deg * RADA_PI / 180.0;
    o->watchdog_s = watchdog_s;
}

/* ClosedLoop.swap: the new controller's state from which its first command gives the motors
 * what the running one would have given them this period. */
static void swap_to(rada_onboard *o, int to, const double refs[5], const double y[5],
                    double now) {
    const rada_controller *old = &o->slot[o->active], *nc = &o->slot[to];
    double x_hat[8], xs[RADA_MAX_STATES], u_old[5], u[5];
    int i;
    for (i = 0; i < 5; ++i) x_hat[i] = y[i];
    for (i = 0; i < 3; ++i) x_hat[5 + i] = (y[i] - o->prev_y[i]) / RADA_CONTROL_PERIOD_S;
    if (old->kind == RADA_KIND_STATE_SPACE)
        for (i = 0; i < old->n; ++i)
            if (old->roles[i] < 8) x_hat[old->roles[i]] = o->x[i];
    memcpy(xs, o->x, sizeof xs);
    rada_controller_step(old, xs, refs, y, u_old);
    continue_command(u_old, old, nc, y[2], refs, u);
    rada_controller_bumpless(nc, x_hat, u, refs, y, o->x);
    o->active = to;
    o->slot_since[to] = now;
    o->swaps += 1;
}

static void record_refuse(rada_onboard *o, int reason) {
    o->rec_state = RADA_UPDATE_REFUSED;
    o->rec_reason = (uint8_t)reason;
}

/* A complete blob of the current transfer: check it, swap it in at this boundary. */
static void complete(rada_onboard *o, uint64_t id, uint32_t transfer, int fallen, double now,
                     const double refs[5], const double y[5]) {
    int r = rada_controller_parse(o->blob, o->rec_total, 1, id, &o->candidate, &o->scratch);
    int to = 1 - o->active;
    if (r != 0) {
        record_refuse(o, r);
        return;
    }
    if (fallen) {
        record_refuse(o, RADA_REASON_FALLEN);
        return;
    }
    o->rec_state = RADA_UPDATE_IN_FORCE;
    o->rec_reason = RADA_REASON_NONE;
    if (id == o->slot_id[o->active]) return; /* already in force: nothing to swap */
    o->slot[to] = o->candidate;
    o->slot_id[to] = id;
    o->slot_transfer[to] = transfer;
    swap_to(o, to, refs, y, now);
    o->has_previous = 1;
    o->watching = o->watchdog_s > 0.0;
    o->watch_until = now + o->watchdog_s;
}

static void take_chunk(rada_onboard *o, const rada_update_chunk *c, int fallen, double now,
                       const double refs[5], const double y[5]) {
    uint16_t all;
    if (c->update_id == o->rec_id && c->transfer == o->rec_transfer) {
        if (o->rec_state != RADA_UPDATE_RECEIVING) return; /* a resend after the end */
        if (c->count != o->rec_count || c->total != o->rec_total) {
            record_refuse(o, RADA_REASON_FORMAT);
            return;
        }
    } else {
        o->rec_id = c->update_id;
        o->rec_transfer = c->transfer;
        o->rec_state = RADA_UPDATE_RECEIVING;
        o->rec_reason = RADA_REASON_NONE;
        o->rec_chunks = 0;
        o->rec_count = c->count;
        o->rec_total = c->total;
    }
    o->last_chunk_at = now;
    if (!(o->rec_chunks >> c->index & 1u)) {
        memcpy(o->blob + (size_t)c->index * RADA_UPDATE_CHUNK, c->data, c->used);
        o->rec_chunks = (uint16_t)(o->rec_chunks | (1u << c->index));
    }
    all = (uint16_t)((1u << o->rec_count) - 1u);
    if ((o->rec_chunks & all) == all) complete(o, c->update_id, c->transfer, fallen, now, refs, y);
}

static void take_rollback(rada_onboard *o, const rada_rollback *r, int fallen, double now,
                          const double refs[5], const double y[5]) {
    if (o->rec_transfer == r->transfer && o->rec_id == r->from_id &&
        (o->rec_state == RADA_UPDATE_ROLLED_BACK || o->rec_state == RADA_UPDATE_REFUSED))
        return; /* a resend of the request the record holds */
    o->rec_id = r->from_id;
    o->rec_transfer = r->transfer;
    o->rec_chunks = 0;
    if (r->from_id != o->slot_id[o->active]) {
        record_refuse(o, RADA_REASON_NOT_IN_FORCE);
    } else if (!o->has_previous) {
        record_refuse(o, RADA_REASON_NO_PREVIOUS);
    } else if (fallen) {
        record_refuse(o, RADA_REASON_FALLEN);
    } else {
        swap_to(o, 1 - o->active, refs, y, now);
        o->has_previous = 0;
        o->watching = 0;
        o->rec_state = RADA_UPDATE_ROLLED_BACK;
        o->rec_reason = RADA_REASON_REQUESTED;
    }
}

static void watchdog(rada_onboard *o, int fallen, double now, const double refs[5],
                     const double y[5]) {
    int undone = o->active;
    if (!o->watching) return;
    if (now > o->watch_until) {
        o->watching = 0;
        return;
    }
    if (!(fabs(y[0]) > o->watchdog_rad || fabs(y[1]) > o->watchdog_rad)) return;
    o->watching = 0;
    if (!o->has_previous || fallen) return;
    swap_to(o, 1 - o->active, refs, y, now);
    o->has_previous = 0;
    o->rec_id = o->slot_id[undone];
    o->rec_transfer = o->slot_transfer[undone];
    o->rec_state = RADA_UPDATE_ROLLED_BACK;
    o->rec_reason = RADA_REASON_WATCHDOG;
}

void rada_onboard_period(rada_onboard *o, const rada_packet *packets, size_t n, double now,
                         int fallen, const double refs[5], const double y[5], double U[5],
                         double motors[8]) {
    size_t k;
    int i;
    if (!o->started) {
        o->started = 1;
        o->slot_since[o->active] = now; /* the built-in controller's first period */
        memcpy(o->prev_y, y, sizeof o->prev_y);
    }
    for (k = 0; packets != NULL && k < n; ++k) {
        if (packets[k].type == RADA_TYPE_UPDATE)
            take_chunk(o, &packets[k].update, fallen, now, refs, y);
        else if (packets[k].type == RADA_TYPE_ROLLBACK)
            take_rollback(o, &packets[k].rollback, fallen, now, refs, y);
    }
    if (o->rec_state == RADA_UPDATE_RECEIVING && now - o->last_chunk_at > RADA_STALL_S)
        record_refuse(o, RADA_REASON_INCOMPLETE);
    watchdog(o, fallen, now, refs, y);
    if (fallen) {
        for (i = 0; i < 5; ++i) U[i] = 0.0;
        for (i = 0; i < 8; ++i) motors[i] = 0.0;
    } else {
        rada_controller_step(&o->slot[o->active], o->x, refs, y, U);
        rada_controller_mix(&o->slot[o->active], U, y, refs, motors);
    }
    memcpy(o->prev_y, y, sizeof o->prev_y);
}

void rada_onboard_fields(const rada_onboard *o, rada_telemetry *t) {
    t->controller = (uint8_t)o->slot[o->active].code;
    t->controller_id = o->slot_id[o->active];
    t->swap_time = o->slot_since[o->active];
    t->update_id = o->rec_id;
    t->update_transfer = o->rec_transfer;
    t->update_state = o->rec_state;
    t->update_reason = o->rec_reason;
    t->update_chunks = o->rec_chunks;
}
