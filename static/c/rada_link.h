/* rada_link.h: the robot's end of the RADA UDP link, protocol version 3 (docs/telemetry.md).
 *
 * C99 and libc only (stdint, string, stdio for /dev/urandom, math for isfinite, time for the
 * seeding fallback). No allocation, no global mutable state: everything lives in the caller's
 * rada_link. Every function is safe on any input: a decoder never reads outside buf[0..len), an
 * encoder never writes outside buf[0..cap). SHA-256 and HMAC-SHA256 are implemented inside.
 *
 * The robot decodes the console's packets (rada_packet_decode: commands, controller update
 * chunks, rollback requests, one sequence space) and encodes telemetry (rada_telemetry_encode);
 * a rada_link holds the session binding of app/link/auth.py's Endpoint with the same rules and
 * the same drop reasons. Every call takes the robot's clock `now` [s] (any monotonic clock):
 *
 *   - the robot's session id is drawn once at init; its challenge at init, every
 *     RADA_CHALLENGE_PERIOD_S (0.1 s) after (at the first decode or encode past it), and
 *     whenever a new peer (console) session is accepted; both are random and nonzero. The last
 *     RADA_CHALLENGE_MEMORY challenges are remembered with their draw times;
 *   - with a key, a packet from the current peer session must echo a challenge drawn at most
 *     RADA_AGE_BOUND_S (0.3 s) ago (older but remembered: STALE; never drawn or forgotten:
 *     STALE_SESSION), and be newer than the newest accepted (serial arithmetic on uint32, the
 *     newest and the 63 before it remembered for duplicates). One refused for its echo still
 *     teaches its challenge if it is the newest of that session so far, so both ends recover
 *     from a silence longer than the bound. A packet from any other session must echo a
 *     challenge drawn within the bound and since the last new peer session was accepted, and
 *     then opens a new peer session (fresh sequencer, new challenge). Until a first peer
 *     session is accepted, the challenge of every authenticated packet refused as stale is
 *     learned (bootstrap), so the next telemetry echoes it;
 *   - without a key: tagged packets are refused (UNEXPECTED_TAG), the CRC32 is checked, there
 *     is no echo rule and no bounded age, and a new session id starts a fresh sequencer;
 *   - a session id or challenge of 0 is RANGE.
 *
 * Session ids and challenges come from a SplitMix64 generator seeded at rada_link_init from 8
 * bytes of /dev/urandom. If that cannot be read, a keyed link refuses every command
 * (RADA_DROP_INTERNAL): ids that a restart may repeat would let a command recorded before the
 * restart in again. Unkeyed, ids then come from time(NULL), clock() and the link's address. A
 * robot without /dev/urandom seeds rada_link_init_seeded from a hardware entropy source, which
 * is also how the tests get deterministic ids.
 */
#ifndef RADA_LINK_H
#define RADA_LINK_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define RADA_PROTOCOL_VERSION 3
#define RADA_TYPE_TELEMETRY 1
#define RADA_TYPE_COMMAND 2
#define RADA_TYPE_UPDATE 3
#define RADA_TYPE_ROLLBACK 4
#define RADA_AUTH_CRC 0
#define RADA_AUTH_TAG 1
#define RADA_HEADER_SIZE 44
#define RADA_TAG_SIZE 16
#define RADA_KEY_SIZE 32 /* the length of a key file; the library takes any length */
#define RADA_TELEMETRY_SIZE 263        /* with a CRC trailer */
#define RADA_TELEMETRY_TAGGED_SIZE 275 /* with a tag trailer */
#define RADA_COMMAND_SIZE 77
#define RADA_COMMAND_TAGGED_SIZE 89
#define RADA_UPDATE_SIZE 1092
#define RADA_UPDATE_TAGGED_SIZE 1104
#define RADA_ROLLBACK_SIZE 60
#define RADA_ROLLBACK_TAGGED_SIZE 72
#define RADA_MAX_PACKET_SIZE 1104
#define RADA_SEQ_WINDOW 64 /* the newest and the 63 before it */
#define RADA_HEARTBEAT_TIMEOUT_S 0.25
/* keyed: a command holds at most this long after its echo's draw: the age bound and five
 * periods (one accepted at the edge of the bound still holds for five) */
#define RADA_HOLD_S (RADA_AGE_BOUND_S + 5.0 / RADA_TELEMETRY_RATE_HZ)
#define RADA_TELEMETRY_RATE_HZ 100.0
#define RADA_PI 3.14159265358979323846
#define RADA_ANGLE_LIMIT (4.0 * RADA_PI) /* |psi_ref| above this: RANGE */
#define RADA_YAW_REF_LIMIT RADA_PI       /* the robot clamps psi_ref to +-this (REFS_CLAMPED) */
#define RADA_CHALLENGE_PERIOD_S 0.1
#define RADA_AGE_BOUND_S 0.3
#define RADA_CHALLENGE_MEMORY 128
#define RADA_UPDATE_CHUNK 1024    /* payload bytes of an update chunk */
#define RADA_UPDATE_MAX_CHUNKS 16 /* chunks of one update at most */
#define RADA_UPDATE_MAX_BYTES (RADA_UPDATE_CHUNK * RADA_UPDATE_MAX_CHUNKS)

/* Telemetry status bits (app/link/protocol.py Flag). */
#define RADA_FLAG_ARMED 0x0001u
#define RADA_FLAG_FALLEN 0x0002u
#define RADA_FLAG_HEARTBEAT_LOST 0x0004u
#define RADA_FLAG_REFS_CLAMPED 0x0008u
#define RADA_FLAG_SIMULATED 0x0010u
#define RADA_FLAG_COMMANDED 0x0020u /* a command was accepted: last_command_seq is meaningful */

/* rada_packet_decode's results: 0 accepted, else the drop reason. The names (rada_drop_name)
 * and the numbers are app/link/protocol.py's DROP_REASONS (not the order of the checks). */
enum rada_result {
    RADA_ACCEPTED = 0,
    RADA_DROP_TRUNCATED = -1,
    RADA_DROP_OVERSIZED = -2,
    RADA_DROP_MAGIC = -3,
    RADA_DROP_VERSION = -4,
    RADA_DROP_TYPE = -5,
    RADA_DROP_UNEXPECTED_TYPE = -6,
    RADA_DROP_AUTH = -7,
    RADA_DROP_UNAUTHENTICATED = -8,
    RADA_DROP_UNEXPECTED_TAG = -9,
    RADA_DROP_BAD_TAG = -10,
    RADA_DROP_CRC = -11,
    RADA_DROP_NONFINITE = -12,
    RADA_DROP_RANGE = -13,
    RADA_DROP_STALE_SESSION = -14,
    RADA_DROP_DUPLICATE = -15,
    RADA_DROP_OUT_OF_ORDER = -16,
    RADA_DROP_INTERNAL = -17, /* Python: a decoder bug; C: only for a NULL link (a caller bug) */
    RADA_DROP_STALE = -18     /* echoes a challenge drawn more than RADA_AGE_BOUND_S ago */
};
#define RADA_DROP_COUNT 18

/* The telemetry's update_state (app/link/protocol.py UpdateState). */
#define RADA_UPDATE_NONE 0
#define RADA_UPDATE_RECEIVING 1
#define RADA_UPDATE_REFUSED 2
#define RADA_UPDATE_IN_FORCE 3
#define RADA_UPDATE_ROLLED_BACK 4

/* The telemetry's update_reason (app/link/protocol.py UPDATE_REASONS, docs/telemetry.md). */
#define RADA_REASON_NONE 0
#define RADA_REASON_FORMAT 1
#define RADA_REASON_SIZE 2
#define RADA_REASON_PERIOD 3
#define RADA_REASON_NONFINITE 4
#define RADA_REASON_BOUNDS 5
#define RADA_REASON_FORM 6
#define RADA_REASON_UNSTABLE 7
#define RADA_REASON_ID 8
#define RADA_REASON_FALLEN 9
#define RADA_REASON_INCOMPLETE 10
#define RADA_REASON_REQUESTED 16
#define RADA_REASON_WATCHDOG 17
#define RADA_REASON_NO_PREVIOUS 18
#define RADA_REASON_NOT_IN_FORCE 19

/* One command, console -> robot. */
typedef struct {
    double psi_ref;     /* yaw reference [rad] */
    double xdot_ref;    /* earth-frame x velocity reference [m/s] */
    double ydot_ref;    /* earth-frame y velocity reference [m/s] */
    int stop;           /* 1: bring all references to zero and hold */
    uint32_t heartbeat; /* commands sent since the driver last engaged the deadman */
    uint32_t seq;       /* the console's sequence number */
    double timestamp;   /* the console's clock at sending [s] */
    double drawn_at;    /* keyed: when the robot drew the challenge it echoes (robot clock);
                           unkeyed: its arrival (`now` of the decode) */
} rada_command;

/* One chunk of a controller update, console -> robot. */
typedef struct {
    uint64_t update_id; /* the first 8 bytes of SHA-256 of the blob, big-endian */
    uint32_t transfer;  /* the console's transfer number (nonzero) */
    uint16_t index, count;
    uint32_t total;     /* the blob's length [bytes] */
    uint16_t used;      /* bytes of data that belong to the blob (the rest is zero) */
    uint8_t data[RADA_UPDATE_CHUNK];
} rada_update_chunk;

/* A rollback request, console -> robot: acted on only while from_id is in force. */
typedef struct {
    uint64_t from_id;
    uint32_t transfer;
} rada_rollback;

/* One accepted packet of the console's stream. */
typedef struct {
    int type;           /* RADA_TYPE_COMMAND, RADA_TYPE_UPDATE or RADA_TYPE_ROLLBACK */
    uint32_t seq;       /* the console's sequence number (one space for the three types) */
    double timestamp;   /* the console's clock at sending [s] */
    rada_command command;        /* type COMMAND */
    rada_update_chunk update;    /* type UPDATE */
    rada_rollback rollback;      /* type ROLLBACK */
} rada_packet;

/* One telemetry packet, robot -> console; names and order of rada_model/names.py. */
typedef struct {
    double y[5];          /* phi, theta, psi [rad], xdot, ydot [m/s] */
    double positions[2];  /* x, y [m], earth frame */
    double U[5];          /* u_phi, u_theta, u_psi, u_x, u_y [PWM] */
    float motors[8];      /* u1..u4, uw1..uw4 after mixing [PWM] */
    double refs[5];       /* phi_ref, theta_ref, psi_ref, xdot_ref, ydot_ref in force */
    float batteries[2];   /* V_quad, V_bat [V] */
    uint8_t controller;   /* 0 none, 1 pid, 2 lqg, 3 lqg-split, 4 lqg-pendulum-openloop */
    uint16_t flags;       /* RADA_FLAG_* */
    uint32_t last_command_seq; /* seq of the last command accepted (with RADA_FLAG_COMMANDED) */
    double timestamp;     /* the robot's clock at sending [s] */
    uint64_t controller_id;   /* the controller in force (0: the built-in one) */
    double swap_time;         /* robot clock of the first period it ran [s] */
    uint64_t update_id;       /* the last update or rollback request (0: none) */
    uint32_t update_transfer; /* its transfer number */
    uint8_t update_state;     /* RADA_UPDATE_NONE .. RADA_UPDATE_ROLLED_BACK */
    uint8_t update_reason;    /* RADA_REASON_* */
    uint16_t update_chunks;   /* bitmap of its chunks received */
} rada_telemetry;

/* SHA-256 (FIPS 180-4), incremental. */
typedef struct {
    uint32_t h[8];
    uint64_t bytes; /* message length so far */
    uint8_t block[64];
    size_t used;    /* bytes in block */
} rada_sha256_ctx;

/* One remembered challenge. */
typedef struct {
    uint64_t challenge;
    double drawn_at;   /* the robot's clock when it was drawn */
    uint32_t draw;     /* its draw number (1, 2, ...) */
} rada_challenge;

/* The robot's end of the link. Read the counters freely; change nothing else but tx_seq. */
typedef struct {
    int keyed;                   /* a key was given */
    int unseeded;                /* keyed, but no entropy at rada_link_init: commands refused */
    rada_sha256_ctx hmac_inner;  /* SHA-256 state after (key ^ ipad), keyed only */
    rada_sha256_ctx hmac_outer;  /* SHA-256 state after (key ^ opad), keyed only */
    uint64_t rng;                /* SplitMix64 state */
    uint64_t my_session;         /* fixed after init */
    uint64_t my_challenge;       /* sent in every telemetry; the console echoes it */
    rada_challenge ring[RADA_CHALLENGE_MEMORY]; /* the last challenges, ring[ring_head] newest */
    uint32_t ring_head, ring_used, draws;
    uint32_t min_new_session_draw; /* a new peer session echoes a draw at least this one */
    int has_peer;                /* a peer session has been accepted */
    uint64_t peer_session;       /* the console's session id (valid if has_peer) */
    uint64_t peer_challenge;     /* what the telemetry echoes (0 before any) */
    int seq_started;             /* the sequencer has accepted a packet of this peer session */
    uint32_t seq_newest;         /* newest accepted command seq */
    uint64_t seq_seen;           /* bit i: seq_newest - i was seen */
    uint32_t peer_newest;        /* newest seq of the peer session accepted or learned from */
    uint32_t tx_seq;             /* the next telemetry sequence number */
    uint32_t accepted;           /* commands accepted */
    uint32_t dropped[RADA_DROP_COUNT]; /* datagrams dropped, by reason: index -code - 1 */
} rada_link;

/* Initialise a link with a key (NULL or key_len 0: unkeyed, CRC trailers) at the robot's time
 * `now` [s], seeding the session id and challenges from /dev/urandom (unreadable: a keyed link
 * refuses every packet, an unkeyed one falls back to time, clock and the link's address; see
 * the top of this file). */
void rada_link_init(rada_link *link, const uint8_t *key, size_t key_len, double now);
/* The same with an explicit SplitMix64 seed (deterministic tests). */
void rada_link_init_seeded(rada_link *link, const uint8_t *key, size_t key_len, uint64_t seed,
                           double now);
/* Draw a new challenge if the current one is RADA_CHALLENGE_PERIOD_S old (decode and encode
 * do it too). */
void rada_link_tick(rada_link *link, double now);

/* Decode, authenticate, check the age of and sequence one datagram buf[0..len) received on the
 * command port at the robot's time `now` [s]. Returns RADA_ACCEPTED (0) and fills *out (if out
 * is not NULL: its type and the matching member), or a negative RADA_DROP_* code and leaves
 * *out untouched. Counts the result in link->accepted / link->dropped. */
int rada_packet_decode(rada_link *link, const uint8_t *buf, size_t len, double now,
                       rada_packet *out);

/* Encode one telemetry packet into buf[0..cap) with the link's session id, challenge (after a
 * tick at `now`), echo and the next sequence number (link->tx_seq, then incremented), sealed
 * with a tag (keyed) or a CRC. Returns the bytes written (RADA_TELEMETRY_TAGGED_SIZE or
 * RADA_TELEMETRY_SIZE), 0 if cap is too small or a pointer is NULL (nothing written, tx_seq
 * unchanged). Values are written as they are. */
size_t rada_telemetry_encode(rada_link *link, const rada_telemetry *t, double now, uint8_t *buf,
                             size_t cap);

/* The name of a result code: "accepted" for 0, the Python drop reason ("truncated", ...,
 * "stale_session", ...) for a RADA_DROP_* code, "unknown" otherwise. */
const char *rada_drop_name(int code);
/* Datagrams dropped with that code (0 for anything but a RADA_DROP_* code). */
uint32_t rada_link_dropped(const rada_link *link, int code);

/* The heartbeat rule (app/link/protocol.py commanded_refs): the (psi_ref, xdot_ref, ydot_ref)
 * to apply, given the last accepted command (NULL before any), its local arrival time and the
 * local time now [s]. Returns 1 if the heartbeat is lost (no command, it arrived more than
 * timeout ago, or the challenge it echoes was drawn more than hold ago: cmd->drawn_at; use
 * RADA_HEARTBEAT_TIMEOUT_S and RADA_HOLD_S): refs are then zero; 0 otherwise: refs are the
 * command's, or zero if it says stop. Zero psi_ref is yaw 0 in the earth frame: a robot that
 * loses the heartbeat should hold its heading instead, by overwriting refs[0] with the yaw
 * reference in force when it was lost (docs/telemetry.md; onboard_example.c does). */
int rada_commanded_refs(const rada_command *cmd, double received_at, double now, double timeout,
                        double hold, double refs[3]);

/* ------------------------------------------------------------------ controllers
 * A controller in the form the robot runs (controllers/onboard.py's blob: docs/telemetry.md):
 * the LQG of eq. 6.21 as state-space matrices with its state roles, or the PID set's gains. All
 * in fixed-size storage: at most RADA_MAX_STATES states. */
#define RADA_MAX_STATES 32
#define RADA_N_INPUTS 10 /* [Y_ref (5); Y (5)] */
#define RADA_N_OUTPUTS 5 /* U (5) */
#define RADA_CONTROL_PERIOD_S 0.01
#define RADA_KIND_STATE_SPACE 1
#define RADA_KIND_PID 2
#define RADA_MIXING_YAW 0         /* eq. 3.37 at the measured yaw (the LQGs) */
#define RADA_MIXING_ROBOT_FRAME 1 /* eq. 5.1 (the PID set) */
#define RADA_ROLE_INTEGRATOR 16   /* a state's role: 0..7 estimate, 16 + j integrator, */
#define RADA_ROLE_HELD 32         /* 32 + j a past command of input j (a delay line), */
#define RADA_ROLE_OTHER 255       /* 255 other */
#define RADA_WATCHDOG_DEG 6.0     /* the watchdog's defaults (app/robot/onboard.py) */
#define RADA_WATCHDOG_S 10.0
#define RADA_STALL_S 5.0          /* a reassembly with no new chunk this long: incomplete */

typedef struct {
    int kind;        /* RADA_KIND_* */
    int code;        /* the telemetry's controller code: 1 pid, 2 lqg, 3 lqg-split, 5 lqg-preview */
    int mixing;      /* RADA_MIXING_* */
    int discretization; /* PID: 0 forward Euler, 1 backward Euler, 2 Tustin */
    int anti_windup;    /* PID: 0 none, 1 clamp */
    int n;           /* states */
    double Ts, u_nom, sign_offset;
    uint8_t roles[RADA_MAX_STATES];
    int newest[RADA_N_OUTPUTS]; /* the newest state of input j's delay line, -1 without one
                                   (rada_controller_parse finds them) */
    double A[RADA_MAX_STATES * RADA_MAX_STATES]; /* row-major, n x n */
    double B[RADA_MAX_STATES * RADA_N_INPUTS];   /* n x 10 */
    double C[RADA_N_OUTPUTS * RADA_MAX_STATES];  /* 5 x n */
    double D[RADA_N_OUTPUTS * RADA_N_INPUTS];    /* 5 x 10 */
    double gains[5][4];  /* PID: P, I, D, N of roll, pitch, yaw, x, y */
    double limits[5];    /* PID: the anti-windup's command limits */
} rada_controller;

/* Scratch for the checks' stability test (two matrices of the largest size). */
typedef struct {
    double m[2][RADA_MAX_STATES * RADA_MAX_STATES];
} rada_scratch;

/* Read and check a blob buf[0..len) as controllers/onboard.py's decode_blob does, in the same
 * order (id if check_id, format, size, period, nonfinite, bounds, form, unstable). Returns 0
 * and fills *out, or the RADA_REASON_* of the first failing check (*out then undefined). */
int rada_controller_parse(const uint8_t *buf, size_t len, int check_id, uint64_t id,
                          rada_controller *out, rada_scratch *scratch);
/* The update id of a blob: the first 8 bytes of its SHA-256, big-endian. */
uint64_t rada_update_id(const uint8_t *buf, size_t len);
/* One period: U from the state x (advanced in place), the references and the measurement. */
void rada_controller_step(const rada_controller *c, double x[RADA_MAX_STATES],
                          const double refs[5], const double y[5], double U[5]);
/* The state from which c's first command is u_now (controllers/onboard.py bumpless_state for a
 * state-space controller, controllers/pid.py PIDSet.bumpless_state for the PID set); x_hat is
 * eq. 6.1's state estimate (phi, theta, psi, xdot, ydot, phidot, thetadot, psidot). With a
 * delay line on input j its states hold u_now[j] and the integrators are solved so that the
 * command entering the line this period is u_now[j] too (docs/telemetry.md, "The swap"). */
void rada_controller_bumpless(const rada_controller *c, const double x_hat[8],
                              const double u_now[5], const double refs[5], const double y[5],
                              double x[RADA_MAX_STATES]);
/* The eight motor commands of U through c's mixing (eq. 3.37 or eq. 5.1, u_nom, offsets). */
void rada_controller_mix(const rada_controller *c, const double U[5], const double y[5],
                         const double refs[5], double motors[8]);

/* ------------------------------------------------------------------ the robot's controllers
 * app/robot/onboard.py in C: the controller in force (the built-in one at first, id 0), the
 * previous one, the record of the last update or rollback (the telemetry's update_* fields),
 * the reassembly of a transfer, the bumpless swap at a period boundary, the watchdog. Fixed
 * size (about 70 KiB: three controllers, a blob of RADA_UPDATE_MAX_BYTES and the scratch):
 * keep one in static storage. */
typedef struct {
    rada_controller slot[2];   /* slot[active] in force, slot[!active] the previous one */
    uint64_t slot_id[2];
    uint32_t slot_transfer[2];
    double slot_since[2];
    int active, has_previous, started;
    double x[RADA_MAX_STATES]; /* the controller's state */
    double prev_y[5];
    uint64_t rec_id;
    uint32_t rec_transfer;
    uint8_t rec_state, rec_reason;
    uint16_t rec_chunks, rec_count;
    uint32_t rec_total;
    double last_chunk_at;
    uint8_t blob[RADA_UPDATE_MAX_BYTES];
    rada_controller candidate;
    rada_scratch scratch;
    double watchdog_rad, watchdog_s, watch_until;
    int watching;
    uint32_t swaps;            /* swaps done (updates and rollbacks) */
} rada_onboard;

/* Start on `builtin` (id 0) with the watchdog's limit [deg] and window [s] (0: off). */
void rada_onboard_init(rada_onboard *o, const rada_controller *builtin, double watchdog_deg,
                       double watchdog_s);
/* One control period at the robot's time `now`: takes the accepted update chunks and rollback
 * requests packets[0..n) (commands among them are ignored) in order, swaps or rolls back at
 * this boundary, runs the watchdog on the measurement y, then the controller: U and the motor
 * commands (zero if `fallen`). */
void rada_onboard_period(rada_onboard *o, const rada_packet *packets, size_t n, double now,
                         int fallen, const double refs[5], const double y[5], double U[5],
                         double motors[8]);
/* The telemetry's controller fields: controller, controller_id, swap_time, update_*. */
void rada_onboard_fields(const rada_onboard *o, rada_telemetry *t);

/* SHA-256 and HMAC-SHA256 (RFC 2104, any key length), exposed for the tests. */
void rada_sha256_init(rada_sha256_ctx *ctx);
void rada_sha256_update(rada_sha256_ctx *ctx, const void *data, size_t len);
void rada_sha256_final(rada_sha256_ctx *ctx, uint8_t digest[32]);
void rada_sha256(const void *data, size_t len, uint8_t digest[32]);
void rada_hmac_sha256(const uint8_t *key, size_t key_len, const void *msg, size_t len,
                      uint8_t mac[32]);
/* zlib's crc32 of buf[0..len). */
uint32_t rada_crc32(const uint8_t *buf, size_t len);
/* One SplitMix64 draw, advancing *state. */
uint64_t rada_splitmix64(uint64_t *state);

#ifdef __cplusplus
}
#endif
#endif /* RADA_LINK_H */
