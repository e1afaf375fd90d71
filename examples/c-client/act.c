/* srpo-act: one action per line of comma-separated observation values on stdin.
 *   srpo-act SERVICE [DOMAIN [IOX_ROOT]]  <  observations.csv
 * prints "model_version a0 a1 ..." per line, or "error SRPO_CODE_...: message". */
#include <srpo_client.h>
#include <stdio.h>
#include <stdlib.h>

int main(int argc, char **argv) {
    if (argc < 2) { fprintf(stderr, "usage: %s SERVICE [DOMAIN [IOX_ROOT]]\n", argv[0]); return 2; }
    SrpoOptions opts = srpo_options_default();
    opts.domain = argc > 2 ? argv[2] : NULL;
    opts.iox_root = argc > 3 ? argv[3] : NULL;
    SrpoClient *client = NULL;
    SrpoCode code = srpo_client_connect(argv[1], &opts, &client);
    if (code != SRPO_CODE_OK) { fprintf(stderr, "%s: %s\n", srpo_code_name(code), srpo_last_error()); return 1; }
    float obs[256], action[64];
    char line[8192];
    while (fgets(line, sizeof line, stdin)) {
        size_t n = 0;
        for (char *p = line, *end; n < 256; p = end + (*end == ',')) {
            float v = strtof(p, &end);
            if (end == p) break;
            obs[n++] = v;
        }
        SrpoAnswer answer;
        code = srpo_client_act(client, obs, n, action, 64, &answer);
        if (code != SRPO_CODE_OK) { printf("error %s: %s\n", srpo_code_name(code), srpo_last_error()); fflush(stdout); continue; }
        printf("%llu", (unsigned long long)answer.model_version);
        for (uint32_t i = 0; i < answer.act_dim; i++) printf(" %.9g", action[i]);
        printf("\n");
        fflush(stdout);
    }
    srpo_client_close(client);
    return 0;
}
