/*
 * edgedrive's timing qemu TCG plugin: what the Pi 4 timing model (src/edgedrive/pi/pi4_timing.py) needs
 * of each marked region of a guest program, seen as the Cortex-A72 would execute it:
 *   - every translation block executed inside the region, how often, and its raw instruction bytes
 *     (the host prices each block with a port/latency model of the core, llvm-mca's Cortex-A72);
 *   - the guest's load and store addresses run through a simulation of the BCM2711's caches (L1D,
 *     L1I, shared L2; pi4_uarch.h), and each block's fetches through the L1I;
 *   - each block's last instruction, when a branch, run through a branch predictor (pi4_uarch.h).
 * Counted inside the regions, simulated from the first marker on, so that the caches and the
 * predictor are as warm as the calls before the region left them (the guest runs warm-up calls in a
 * region of their own, after the first marker).
 *
 * Plugin API version 1 (qemu 7.2, Debian bookworm's dynamic qemu-user); declarations in
 * qemu_plugin_v1.h. Markers: as insn_plugin.c (lseek(-1, EDGEDRIVE_MARK | (tag << 1) | end)); one
 * region open at a time, tags below MAX_TAGS. One guest thread: a memory access of another vCPU while
 * a region is open is an error (the simulated core is one core).
 *
 * Arguments: out=PATH (required); l1d=SIZE:WAYS, l1i=SIZE:WAYS, l2=SIZE:WAYS, line=BYTES, bp=BITS
 * (required: the geometry comes from conf/edge_cost, not from here). At exit, PATH holds
 *   "region TAG CLOSINGS INSNS"
 *   "cache TAG LEVEL LOADS STORES HITS MISSES EVICTS SEQ_MISSES"   LEVEL l1d, l1i or l2
 *   "branch TAG COND COND_MISS INDIRECT INDIRECT_MISS RETURNS RETURN_MISS"
 *   "access TAG LOADS STORES LOAD_BYTES STORE_BYTES"              the guest's memory operations
 *   "block ID VADDR N_INSNS HEXBYTES"                             each translation executed in a region
 *   "bexec TAG ID COUNT L1D_MISSES L2_MISSES BRANCH_MISSES"        per block and region tag
 *   "error MESSAGE"                                               if anything was inconsistent
 * Sections: a marker of tag SECTION_TAG (opened; its closing is ignored) writes what was counted so far
 * under "section N" (N = 0, 1, ...) and clears the regions and the blocks' counts, not the caches or the
 * predictor: one guest process times several programs in a row (insn_guest.py --bundles), each
 * section read as a run of its own. What follows the last section marker is written at exit under the
 * next section's line; a run with no section marker is written as before, with no section line.
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pi4_uarch.h"
#include "qemu_plugin_v1.h"

EXPORT int qemu_plugin_version = 1;

#define MAX_TAGS 8
#define NO_TAG MAX_TAGS
#define SECTION_TAG (MAX_TAGS - 1)

struct block {
    uint64_t id;
    uint64_t vaddr;
    uint64_t n_insns;
    uint64_t last_pc;
    enum uarch_branch branch; /* of its last instruction */
    size_t n_bytes;
    unsigned char *bytes;
    uint64_t count[MAX_TAGS];
    uint64_t l1d_miss[MAX_TAGS];
    uint64_t l2_miss[MAX_TAGS];
    uint64_t branch_miss[MAX_TAGS];
    struct block *next;
};

struct totals { /* what a region adds up: differences of the simulators' counters over it */
    uint64_t closings, insns;
    uint64_t c[3][6]; /* l1d, l1i, l2: loads, stores, hits, misses, evicts, seq_misses */
    uint64_t b[6];
    uint64_t loads, stores, load_bytes, store_bytes;
};

static struct uarch_cache l1d, l1i, l2;
static struct uarch_predictor bp;
static struct block *blocks; /* every translation, newest first */
static uint64_t n_blocks;
static struct block *prev;   /* the block executed last (its branch resolves at the next block) */
static bool simulating;
static unsigned open_tag = NO_TAG;
static struct totals at_open, sums[MAX_TAGS];
static uint64_t insns_now, loads_now, stores_now, load_bytes_now, store_bytes_now;
static char *out_path;
static const char *error;
static unsigned sections; /* section markers seen */

static void write_section(void);

static void snapshot(struct totals *t)
{
    struct uarch_cache *levels[3] = {&l1d, &l1i, &l2};
    for (int i = 0; i < 3; i++) {
        const struct uarch_cache *c = levels[i];
        uint64_t v[6] = {c->loads, c->stores, c->hits, c->misses, c->evicts, c->seq_misses};
        memcpy(t->c[i], v, sizeof v);
    }
    uint64_t b[6] = {bp.cond, bp.cond_miss, bp.indirect, bp.indirect_miss, bp.returns, bp.return_miss};
    memcpy(t->b, b, sizeof b);
    t->insns = insns_now;
    t->loads = loads_now;
    t->stores = stores_now;
    t->load_bytes = load_bytes_now;
    t->store_bytes = store_bytes_now;
}

static void on_mem(unsigned int vcpu, qemu_plugin_meminfo_t info, uint64_t vaddr, void *userdata)
{
    if (!simulating) {
        return;
    }
    if (vcpu != 0 && open_tag != NO_TAG) {
        error = "a second guest thread accessed memory inside a region: time one thread";
        return;
    }
    uint64_t size = 1ULL << qemu_plugin_mem_size_shift(info);
    uint64_t l1_before = l1d.misses, l2_before = l2.misses;
    if (qemu_plugin_mem_is_store(info)) {
        uarch_cache_store(&l1d, vaddr, size);
        stores_now++;
        store_bytes_now += size;
    } else {
        uarch_cache_load(&l1d, vaddr, size);
        loads_now++;
        load_bytes_now += size;
    }
    if (open_tag != NO_TAG) {
        struct block *b = userdata;
        b->l1d_miss[open_tag] += l1d.misses - l1_before;
        b->l2_miss[open_tag] += l2.misses - l2_before;
    }
}

static void on_exec(unsigned int vcpu, void *userdata)
{
    (void)vcpu;
    struct block *b = userdata;
    if (!simulating) {
        prev = b;
        return;
    }
    bool missed = false;
    if (prev && prev->branch != UARCH_NONE) {
        missed = uarch_predict(&bp, prev->branch, prev->last_pc, b->vaddr);
    }
    if (open_tag != NO_TAG && prev && missed) {
        prev->branch_miss[open_tag]++;
    }
    uint64_t l2_before = l2.misses;
    uarch_cache_load(&l1i, b->vaddr, 4 * b->n_insns);
    if (open_tag != NO_TAG) {
        b->count[open_tag]++;
        b->l2_miss[open_tag] += l2.misses - l2_before;
        insns_now += b->n_insns;
    }
    prev = b;
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    size_t n_bytes = 0;
    for (size_t i = 0; i < n; i++) {
        n_bytes += qemu_plugin_insn_size(qemu_plugin_tb_get_insn(tb, i));
    }
    struct block *b = calloc(1, sizeof *b);
    unsigned char *bytes = malloc(n_bytes ? n_bytes : 1);
    if (!b || !bytes) {
        free(b);
        free(bytes);
        error = "out of memory";
        return;
    }
    size_t at = 0;
    for (size_t i = 0; i < n; i++) {
        struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
        size_t size = qemu_plugin_insn_size(insn);
        memcpy(bytes + at, qemu_plugin_insn_data(insn), size);
        at += size;
        qemu_plugin_register_vcpu_mem_cb(insn, on_mem, QEMU_PLUGIN_CB_NO_REGS, QEMU_PLUGIN_MEM_RW, b);
    }
    uint32_t last = 0;
    if (n_bytes >= 4) {
        memcpy(&last, bytes + n_bytes - 4, 4); /* arm64 is little-endian; every instruction is 4 bytes */
    }
    *b = (struct block){.id = n_blocks++, .vaddr = qemu_plugin_tb_vaddr(tb), .n_insns = n,
                        .last_pc = qemu_plugin_tb_vaddr(tb) + (n ? 4 * (n - 1) : 0),
                        .branch = uarch_branch_kind(last), .n_bytes = n_bytes, .bytes = bytes, .next = blocks};
    blocks = b;
    qemu_plugin_register_vcpu_tb_exec_cb(tb, on_exec, QEMU_PLUGIN_CB_NO_REGS, b);
}

static void on_syscall(qemu_plugin_id_t id, unsigned int vcpu, int64_t num, uint64_t a1, uint64_t a2,
                       uint64_t a3, uint64_t a4, uint64_t a5, uint64_t a6, uint64_t a7, uint64_t a8)
{
    (void)id; (void)vcpu; (void)a3; (void)a4; (void)a5; (void)a6; (void)a7; (void)a8;
    uint64_t tag;
    bool end;
    if (!edgedrive_marker(num, a1, a2, &tag, &end)) {
        return;
    }
    if (tag >= MAX_TAGS) {
        error = "marker tag out of range for the timing plugin";
        return;
    }
    simulating = true;
    if (tag == SECTION_TAG) {
        if (open_tag != NO_TAG) {
            error = "a section marker inside a region";
        } else if (!end) {
            write_section();
        }
        return;
    }
    if (!end) {
        if (open_tag != NO_TAG) {
            error = "a region was opened while another was open";
            return;
        }
        snapshot(&at_open);
        open_tag = (unsigned)tag;
        return;
    }
    if (open_tag != tag) {
        error = "a region was closed that was not the open one";
        return;
    }
    struct totals now;
    snapshot(&now);
    struct totals *s = &sums[tag];
    s->closings++;
    s->insns += now.insns - at_open.insns;
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 6; j++) {
            s->c[i][j] += now.c[i][j] - at_open.c[i][j];
        }
    }
    for (int j = 0; j < 6; j++) {
        s->b[j] += now.b[j] - at_open.b[j];
    }
    s->loads += now.loads - at_open.loads;
    s->stores += now.stores - at_open.stores;
    s->load_bytes += now.load_bytes - at_open.load_bytes;
    s->store_bytes += now.store_bytes - at_open.store_bytes;
    open_tag = NO_TAG;
}

static void write_profile(FILE *out)
{
    static const char *names[3] = {"l1d", "l1i", "l2"};
    for (unsigned t = 0; t < MAX_TAGS; t++) {
        const struct totals *s = &sums[t];
        if (!s->closings) {
            continue;
        }
        fprintf(out, "region %u %llu %llu\n", t, (unsigned long long)s->closings, (unsigned long long)s->insns);
        for (int i = 0; i < 3; i++) {
            fprintf(out, "cache %u %s", t, names[i]);
            for (int j = 0; j < 6; j++) {
                fprintf(out, " %llu", (unsigned long long)s->c[i][j]);
            }
            fputc('\n', out);
        }
        fprintf(out, "branch %u", t);
        for (int j = 0; j < 6; j++) {
            fprintf(out, " %llu", (unsigned long long)s->b[j]);
        }
        fputc('\n', out);
        fprintf(out, "access %u %llu %llu %llu %llu\n", t, (unsigned long long)s->loads,
                (unsigned long long)s->stores, (unsigned long long)s->load_bytes,
                (unsigned long long)s->store_bytes);
    }
    for (const struct block *b = blocks; b; b = b->next) {
        bool used = false;
        for (unsigned t = 0; t < MAX_TAGS; t++) {
            used |= b->count[t] != 0 || b->l1d_miss[t] != 0 || b->branch_miss[t] != 0;
        }
        if (!used) {
            continue;
        }
        fprintf(out, "block %llu %llx %llu ", (unsigned long long)b->id, (unsigned long long)b->vaddr,
                (unsigned long long)b->n_insns);
        for (size_t i = 0; i < b->n_bytes; i++) {
            fprintf(out, "%02x", b->bytes[i]);
        }
        fputc('\n', out);
        for (unsigned t = 0; t < MAX_TAGS; t++) {
            if (b->count[t] || b->l1d_miss[t] || b->branch_miss[t]) {
                fprintf(out, "bexec %u %llu %llu %llu %llu %llu\n", t, (unsigned long long)b->id,
                        (unsigned long long)b->count[t], (unsigned long long)b->l1d_miss[t],
                        (unsigned long long)b->l2_miss[t], (unsigned long long)b->branch_miss[t]);
            }
        }
    }
}

static void clear_counts(void)
{
    memset(sums, 0, sizeof sums);
    for (struct block *b = blocks; b; b = b->next) {
        memset(b->count, 0, sizeof b->count);
        memset(b->l1d_miss, 0, sizeof b->l1d_miss);
        memset(b->l2_miss, 0, sizeof b->l2_miss);
        memset(b->branch_miss, 0, sizeof b->branch_miss);
    }
}

static void write_section(void)
{
    FILE *out = fopen(out_path, sections ? "a" : "w");
    if (!out) {
        error = "cannot write the output file at a section marker";
        return;
    }
    fprintf(out, "section %u\n", sections);
    write_profile(out);
    fclose(out);
    sections++;
    clear_counts();
}

static void on_atexit(qemu_plugin_id_t id, void *userdata)
{
    (void)id; (void)userdata;
    FILE *out = fopen(out_path, sections ? "a" : "w");
    if (!out) {
        fprintf(stderr, "timing: cannot write %s\n", out_path);
        return;
    }
    if (sections) {
        fprintf(out, "section %u\n", sections);
    }
    if (error) {
        fprintf(out, "error %s\n", error);
    }
    if (open_tag != NO_TAG) {
        fprintf(out, "error region %u was still open at exit\n", open_tag);
    }
    write_profile(out);
    fclose(out);
}

static int parse_geometry(const char *text, uint64_t *size, uint64_t *ways)
{
    char *end;
    *size = strtoull(text, &end, 10);
    if (end == text || *end != ':') {
        return -1;
    }
    const char *w = end + 1;
    *ways = strtoull(w, &end, 10);
    return (end == w || *end) ? -1 : 0;
}

EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info, int argc, char **argv)
{
    uint64_t geometry[3][2] = {{0, 0}, {0, 0}, {0, 0}};
    bool have[3] = {false, false, false};
    uint64_t line = 0, bits = 0;
    if (info->system_emulation) {
        fprintf(stderr, "timing: for qemu-user only\n");
        return 1;
    }
    static const char *keys[3] = {"l1d=", "l1i=", "l2="};
    for (int i = 0; i < argc; i++) {
        bool known = false;
        for (int k = 0; k < 3; k++) {
            size_t n = strlen(keys[k]);
            if (strncmp(argv[i], keys[k], n) == 0) {
                if (parse_geometry(argv[i] + n, &geometry[k][0], &geometry[k][1]) != 0) {
                    fprintf(stderr, "timing: %s wants SIZE:WAYS in bytes and ways\n", argv[i]);
                    return 1;
                }
                have[k] = known = true;
            }
        }
        if (known) {
            continue;
        }
        char *end;
        if (strncmp(argv[i], "out=", 4) == 0) {
            out_path = strdup(argv[i] + 4);
        } else if (strncmp(argv[i], "line=", 5) == 0) {
            line = strtoull(argv[i] + 5, &end, 10);
            if (end == argv[i] + 5 || *end) line = 0;
        } else if (strncmp(argv[i], "bp=", 3) == 0) {
            bits = strtoull(argv[i] + 3, &end, 10);
            if (end == argv[i] + 3 || *end) bits = 0;
        } else {
            fprintf(stderr, "timing: unknown argument %s\n", argv[i]);
            return 1;
        }
    }
    if (!out_path || !*out_path || !have[0] || !have[1] || !have[2] || !line || !bits) {
        fprintf(stderr, "timing: out=PATH, l1d=SIZE:WAYS, l1i=SIZE:WAYS, l2=SIZE:WAYS, line=BYTES and bp=BITS "
                        "are required\n");
        return 1;
    }
    if (uarch_cache_init(&l2, geometry[2][0], geometry[2][1], line, NULL) != 0
        || uarch_cache_init(&l1d, geometry[0][0], geometry[0][1], line, &l2) != 0
        || uarch_cache_init(&l1i, geometry[1][0], geometry[1][1], line, &l2) != 0) {
        fprintf(stderr, "timing: a cache's size is not sets x ways x line (power-of-two line)\n");
        return 1;
    }
    if (uarch_predictor_init(&bp, (unsigned)bits) != 0) {
        fprintf(stderr, "timing: bp must be 2..24 bits\n");
        return 1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_vcpu_syscall_cb(id, on_syscall);
    qemu_plugin_register_atexit_cb(id, on_atexit, NULL);
    return 0;
}
